"""Benchmark of the ``calibrate`` stage against ground truth (issue 3's bars): ingest + track +
calibrate on the shared data sets through :func:`worker.pipeline.runner.run_stage` (what the CLI
and the worker run), then the estimated cameras compared with the true ones:

- the estimated camera centres are similarity-aligned to the true ones (robust Umeyama,
  :func:`worker.pipeline.evaluate.compare_poses`), then per frame the rotation difference (deg)
  and the centre difference as % of the mean distance of the true centres from their centroid;
- the focal error (%) against the true focal length (the mean of fx and fy, as the import does);
- registered / total frames, mean reprojection error after the final adjustment, wall times (the
  stage's module imported first, as in a worker's pool process and as pycolmap is:
  :func:`import_stage`; the import's own time is ``calibrate_import_s`` in the JSON).

Ground truth is matched to frames the way ``--cameras`` imports it
(:func:`worker.pipeline.camera_import.match_cameras`): by name for image sets, by the frame number
in the name for videos (``temple_ring_video_par.txt`` has one camera per decoded frame, with the
principal point of the 16 frames that were rotated 180°; ``synthetic_stele/gt`` is a COLMAP model).

    python -m worker.bench_calibrate --out bench/calibrate.json [--only NAME] [--keep DIR]
        [--pycolmap [--pycolmap-max-frames 60] [--pycolmap-max-features 8192]]

``--keep DIR`` keeps each case's workspace under ``DIR/<name>`` and reuses its ingest and track
outputs on the next run (calibrate always runs again), for quick iterations on the calibration.

``--pycolmap`` runs, after our calibration of each case, pycolmap alone on the same decoded frames
(:func:`worker.pipeline.crosscheck.run_pycolmap`: SIFT, exhaustive matching up to
``exhaustive_max_images`` images else each image with its ``overlap`` ring successors,
incremental mapping) and evaluates its model against the ground truth exactly as ours
(:func:`evaluate_model`), with its wall and CPU time per step: the case's ``pycolmap`` block,
plus ``speed_ratio`` = pycolmap wall / our calibrate wall (and ``cpu_ratio``). A case with more
than ``--pycolmap-max-frames`` frames gives pycolmap an even subset (one frame in
``ceil(n / max)``; the block's ``subset`` says which). The machine's speed varies between sessions
by up to 2x, so the JSON also holds a ``machine_speed`` reference (:func:`machine_speed`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from worker.bench import default_datasets, write_results
from worker.pipeline.camera_import import match_cameras
from worker.pipeline.colmap_io import Model, read_model
from worker.pipeline.configs import JobOptions
from worker.pipeline.configs.crosscheck import CrosscheckConfig
from worker.pipeline.crosscheck import (
    KeyFrame,
    PycolmapError,
    PycolmapResult,
    mean_reprojection_error,
    run_pycolmap,
    select_keyframes,
)
from worker.pipeline.evaluate import compare_poses, focal_error, poses_by_name
from worker.pipeline.inputs import import_source
from worker.pipeline.registry import get_stage
from worker.pipeline.runner import StageError, run_stage
from worker.pipeline.sfm.parallel import children_cpu_s
from worker.pipeline.workspace import Workspace, read_json


@dataclass(frozen=True)
class Case:
    """One benchmark input: paths relative to the datasets folder, and the issue's bars."""

    name: str
    source: str
    truth: str
    """A Middlebury ``*_par.txt`` or a COLMAP model folder."""
    bars: dict[str, float]
    """``min_registered`` (frames), ``rot_med_deg``, ``centre_med_pct``, ``focal_pct`` (|error|),
    ``max_s`` (calibrate wall time), ``mean_px`` — those the issue sets for this input."""


CASES: tuple[Case, ...] = (
    Case(
        "templeRing",
        "templeRing/temple_ring.mp4",
        "templeRing/temple_ring_video_par.txt",
        {"min_registered": 46, "centre_med_pct": 0.25, "focal_pct": 1.0, "max_s": 8.0, "mean_px": 0.6},
    ),
    Case(
        "dinoRing",
        "dinoRing/dino_ring.mp4",
        "dinoRing/dinoR_par.txt",
        {"min_registered": 46, "rot_med_deg": 1.0, "centre_med_pct": 0.5, "focal_pct": 3.0, "mean_px": 0.6},
    ),
    Case(
        "templeSparseRing",
        "templeSparseRing",
        "templeSparseRing/templeSR_par.txt",
        {"min_registered": 16, "centre_med_pct": 0.5, "mean_px": 0.6},
    ),
    Case("dinoSparseRing", "dinoSparseRing", "dinoSparseRing/dinoSR_par.txt", {"min_registered": 12, "mean_px": 0.6}),
    Case(
        "synthetic_stele",
        "synthetic_stele/video.mp4",
        "synthetic_stele/gt",
        {
            "min_registered": 240,
            "rot_med_deg": 0.05,
            "centre_med_pct": 0.1,
            "focal_pct": 0.2,
            "max_s": 60.0,
            "mean_px": 0.6,
        },
    ),
)


def import_images(source: Path, input_dir: Path) -> None:
    """Import an image folder's images only (a dataset folder also holds text files)."""
    if source.is_file():
        import_source(source, input_dir)
        return
    staged = Path(tempfile.mkdtemp(prefix="apadana-bench-src-"))
    try:
        for p in sorted(source.glob("*.png")):
            os.symlink(p, staged / p.name)
        import_source(staged, input_dir)
    finally:
        shutil.rmtree(staged, ignore_errors=True)


def evaluate(root: Path, truth: Path) -> dict[str, Any]:
    """The calibration in ``root/calibration`` against the true cameras of ``truth``."""
    return evaluate_model(read_model(root / "calibration"), read_json(root / "frames" / "index.json"), truth)


def evaluate_model(est: Model, index: dict[str, Any], truth: Path) -> dict[str, Any]:
    """A model ``est`` (images named by frame ``name``) against the true cameras of ``truth``,
    matched to the frames of ``index`` (``frames/index.json``); compared over the images both
    have (``compared``). ``ValueError`` with fewer than 3 in common."""
    width, height = int(index["width"]), int(index["height"])
    ref = match_cameras(truth, index["frames"], width, height, video=index.get("source") == "video").model
    cmp = compare_poses(poses_by_name(est), poses_by_name(ref))
    f_est = float(next(iter(est.cameras.values())).params[0])
    f_ref = [float(c.params[0]) for c in ref.cameras.values()]
    worst = sorted(cmp["per_image"], key=lambda p: -p["rotation_deg"])[:3]
    return {
        "compared": cmp["common"],
        "alignment_inliers": cmp["inliers"],
        "rot_med_deg": cmp["rotation_deg"]["median"],
        "rot_max_deg": cmp["rotation_deg"]["max"],
        "centre_med_pct": cmp["centre_pct"]["median"],
        "centre_max_pct": cmp["centre_pct"]["max"],
        "focal_px": f_est,
        "focal_true_px": f_ref[0],
        "focal_pct": 100.0 * focal_error(f_est, f_ref[0]),
        "worst_rotation": [{k: p[k] for k in ("name", "rotation_deg", "centre_pct")} for p in worst],
    }


def check_bars(result: dict[str, Any], bars: dict[str, float]) -> dict[str, bool]:
    """Which of the issue's bars the result meets (a figure that is missing or ``None``, e.g. of
    a failed run, meets none)."""
    out: dict[str, bool] = {}
    for key, bar in bars.items():
        if key == "min_registered":
            out[key] = (result.get("registered") or 0) >= bar
            continue
        value = result.get("calibrate_s" if key == "max_s" else key)
        out[key] = value is not None and (abs(value) if key == "focal_pct" else value) <= bar
    return out


def subset_bars(bars: dict[str, float], frames: int, frames_total: int) -> dict[str, float]:
    """The bars for a run on ``frames`` of the case's ``frames_total``: ``min_registered``
    scaled down in proportion (rounded up), the others as they are."""
    if "min_registered" not in bars or frames >= frames_total:
        return bars
    return bars | {"min_registered": float(-(-bars["min_registered"] * frames // frames_total))}


# --------------------------------------------------------------------------------------------
# pycolmap beside ours


@dataclass(frozen=True)
class PycolmapBench:
    """How pycolmap is run beside our calibration (``--pycolmap``)."""

    max_frames: int = 60
    """Most frames given to pycolmap; a case with more gets one frame in ``ceil(n / max_frames)``
    (:func:`crosscheck.select_keyframes` without a key-frame list): the 240-frame stele in full
    takes ~15 min here."""
    max_features: int = 8192
    """SIFT features per image: COLMAP's default (the issue's pycolmap column), not the
    crosscheck stage's 2048."""

    def config(self) -> CrosscheckConfig:
        """The crosscheck options of the run (matching: exhaustive up to ``exhaustive_max_images``
        images, else the sequential ring of ``overlap`` successors; both the stage's defaults)."""
        return CrosscheckConfig(max_images=self.max_frames, max_features=self.max_features, fallback_step=0)


@dataclass
class StepClock:
    """A progress callback for :func:`crosscheck.run_pycolmap` that notes the CPU time
    (``time.process_time``: every thread of the process, pycolmap's included) at the start of
    each of its steps, recognised by the step's progress message (the wall time per step is
    pycolmap's own ``times_s``)."""

    marks: dict[str, float] = field(default_factory=dict)

    STEPS = (("SIFT", "extract"), ("matching", "match"), ("mapping", "map"))

    def __call__(self, _fraction: float, message: str) -> None:
        for word, step in self.STEPS:
            if word in message and step not in self.marks:
                self.marks[step] = time.process_time()

    def cpu_s(self, end_cpu: float) -> dict[str, float | None]:
        """CPU seconds of each step: from its mark to the next started step's, the last to
        ``end_cpu`` (``None`` for a step that never started)."""
        started = [(step, self.marks[step]) for _word, step in self.STEPS if step in self.marks]
        ends = [begin for _step, begin in started[1:]] + [end_cpu]
        out: dict[str, float | None] = {step: None for _word, step in self.STEPS}
        out |= {step: round(end - begin, 3) for (step, begin), end in zip(started, ends, strict=True)}
        return out


def subset_note(keyframes: list[KeyFrame], n_frames: int) -> str:
    """How the frames given to pycolmap were chosen, for the JSON and the table."""
    if len(keyframes) == n_frames:
        return f"all {n_frames} frames"
    step = keyframes[1].index - keyframes[0].index if len(keyframes) > 1 else n_frames
    return f"{len(keyframes)} of {n_frames} frames (one in {step})"


def bench_pycolmap(root: Path, truth: Path, settings: PycolmapBench) -> dict[str, Any]:
    """pycolmap alone on the frames of the workspace ``root`` (all, or the subset of
    :class:`PycolmapBench`), evaluated against ``truth`` as ours is: the keys of our result
    (``registered``, ``frames``, ``mean_px``, ``calibrate_s`` and ``calibrate_cpu_s`` for the whole
    run, ``timings_s`` / ``timings_cpu_s`` per step, and :func:`evaluate_model`'s) plus pycolmap's
    own figures. Its failures are reported (``reason`` or ``error``), never raised."""
    index = read_json(root / "frames" / "index.json")
    cfg = settings.config()
    keyframes, _source = select_keyframes(index["frames"], None, cfg)
    clock = StepClock()
    wall0, cpu0 = time.perf_counter(), time.process_time()
    try:
        run = run_pycolmap(keyframes, root / "frames", cfg, clock)
    except PycolmapError as e:
        run = PycolmapResult(None, {"images": len(keyframes), "reason": str(e)})
    wall, cpu = time.perf_counter() - wall0, time.process_time()
    fig = run.figures
    out: dict[str, Any] = {
        "frames": len(keyframes),
        "frames_total": len(index["frames"]),
        "subset": subset_note(keyframes, len(index["frames"])),
        "max_features": cfg.max_features,
        "matching": fig.get("matching"),
        "calibrate_s": round(wall, 3),
        "calibrate_cpu_s": round(cpu - cpu0, 3),
        "registered": len(run.model.images) if run.model is not None else 0,
        "mean_px": mean_reprojection_error(run.model) if run.model is not None else None,
        "points": fig.get("points"),
        "timings_s": fig.get("times_s"),
        "timings_cpu_s": clock.cpu_s(cpu),
    }
    out |= {k: fig[k] for k in ("keypoints_median", "verified_pairs", "camera", "attempts", "reason") if k in fig}
    if run.model is not None:
        try:
            out |= evaluate_model(run.model, index, truth)
        except ValueError as e:  # fewer than 3 registered: nothing to align
            out["error"] = f"not evaluated: {e}"
    return out


def machine_speed(repeats: int = 3) -> dict[str, Any]:
    """A fixed reference workload, so that times from different sessions can be compared: the
    best of ``repeats`` CPU (and wall) seconds of cv2 SIFT detection on a fixed synthetic
    960×720 image (one OpenCV thread) and of a fixed single-threaded numpy workload (sort of
    4·10⁶ float64, 1024×1024 complex FFT and back), and the load average when measured. ~1 s in all."""
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur((rng.random((720, 960)) * 255).astype(np.uint8), (0, 0), 1.5)
    values, grid = rng.random(4_000_000), rng.random((1024, 1024))
    sift = cv2.SIFT.create()

    def numpy_work() -> None:
        np.sort(values)
        np.fft.ifft2(np.fft.fft2(grid))

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        out: dict[str, Any] = {"load_avg": [round(v, 2) for v in os.getloadavg()]}
        for name, work in (("sift", lambda: sift.detect(image, None)), ("numpy", numpy_work)):
            runs = []
            for _ in range(repeats):
                w, c = time.perf_counter(), time.process_time()
                work()
                runs.append((time.process_time() - c, time.perf_counter() - w))
            out[f"{name}_cpu_s"], out[f"{name}_wall_s"] = (round(min(r[i] for r in runs), 4) for i in (0, 1))
        return out
    finally:
        cv2.setNumThreads(threads)


# --------------------------------------------------------------------------------------------
# one case


def import_stage() -> float:
    """Import the calibrate stage's module (SciPy's linear algebra and rotations, the ``sfm``
    package) and return the seconds it took. The stage is then timed as a worker's pool process
    runs it, its modules imported when the process started (``worker.tasks``), and as pycolmap's
    runs are timed, ``pycolmap`` imported with this module; the import is reported on its own
    (``calibrate_import_s``): a process's first job would pay it once."""
    t0 = time.perf_counter()
    get_stage("calibrate").load()
    return round(time.perf_counter() - t0, 3)


def calibrate_ours(root: Path, truth: Path, options: JobOptions) -> dict[str, Any]:
    """Our calibrate stage on the workspace ``root`` (ingest and track done), evaluated."""
    t0 = time.perf_counter()
    cpu0 = time.process_time() + children_cpu_s()  # the forked children too
    try:
        report = run_stage(root, "calibrate", options, force=True).report
    except StageError as exc:
        return {"error": str(exc), "calibrate_s": round(time.perf_counter() - t0, 3)}
    result = {
        "calibrate_s": round(time.perf_counter() - t0, 3),
        "calibrate_cpu_s": round(time.process_time() + children_cpu_s() - cpu0, 3),
        "registered": report["registered"],
        "keyframes": report.get("keyframe_count"),
        "mean_px": report["reprojection"]["mean_px"],
        "median_px": report["reprojection"]["median_px"],
        "points": report.get("points"),
        "distortion": report.get("distortion"),
        "matching": report.get("matching"),
        "timings_s": report.get("timings_s"),
        "timings_cpu_s": report.get("timings_cpu_s"),
        "failures": report.get("failures", [])[:10],
    }
    return result | evaluate(root, truth)


def bench_case(
    datasets: Path, case: Case, keep: Path | None, options: JobOptions, pycolmap: PycolmapBench | None = None
) -> dict[str, Any]:
    """Run ingest, track and calibrate on one case and evaluate it; with ``pycolmap``, then
    pycolmap alone on the same frames (:func:`bench_pycolmap`)."""
    root = keep / case.name if keep is not None else Path(tempfile.mkdtemp(prefix="apadana-bench-"))
    try:
        if not (root / "input").is_dir():
            root.mkdir(parents=True, exist_ok=True)
            import_images(datasets / case.source, Workspace(root).input_dir)
        t0 = time.perf_counter()
        ingest = run_stage(root, "ingest", options)
        t1 = time.perf_counter()
        track = run_stage(root, "track", options)
        t2 = time.perf_counter()
        result: dict[str, Any] = {
            "case": case.name,
            "frames": ingest.report["kept"],
            "load_avg": round(os.getloadavg()[0], 2),
            "ingest_s": round(t1 - t0, 3) if not ingest.skipped else None,
            "track_s": round(t2 - t1, 3) if not track.skipped else None,
        }
        result |= calibrate_ours(root, datasets / case.truth, options)
        result["bars_met"] = check_bars(result, case.bars)
        if pycolmap is not None:
            py = bench_pycolmap(root, datasets / case.truth, pycolmap)
            py["bars_met"] = check_bars(py, subset_bars(case.bars, py["frames"], py["frames_total"]))
            py["speed_ratio"] = round(py["calibrate_s"] / result["calibrate_s"], 2)
            if result.get("calibrate_cpu_s"):
                py["cpu_ratio"] = round(py["calibrate_cpu_s"] / result["calibrate_cpu_s"], 2)
            result["pycolmap"] = py
        return result
    finally:
        if keep is None:
            shutil.rmtree(root, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# output


def _cell(value: Any, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def _row(label: str, r: dict[str, Any]) -> str:
    """One table line of a result (ours, or a ``pycolmap`` block); ``*`` marks a missed bar."""
    met = r.get("bars_met", {})

    def mark(key: str) -> str:
        return "*" if met.get(key) is False else " "

    reg = f"{r.get('registered', 0)}/{r['frames']}"
    return (
        f"{label:18} {reg:>7}{mark('min_registered')}"
        f" {_cell(r.get('rot_med_deg'), '.3f'):>7}{mark('rot_med_deg')}"
        f" {_cell(r.get('rot_max_deg'), '.3f'):>8}"
        f" {_cell(r.get('centre_med_pct'), '.3f'):>8}{mark('centre_med_pct')}"
        f" {_cell(r.get('focal_pct'), '+.2f'):>7}{mark('focal_pct')}"
        f" {_cell(r.get('mean_px'), '.3f'):>7}{mark('mean_px')}"
        f" {_cell(r.get('calibrate_s'), '.1f'):>6}{mark('max_s')}"
        f" {_cell(r.get('calibrate_cpu_s'), '.1f'):>7}"
        f" {_cell(r.get('speed_ratio'), '.2f'):>6}"
        f" {_cell(r.get('cpu_ratio'), '.2f'):>6}"
    )


def print_table(results: list[dict[str, Any]]) -> None:
    """One line per case, and with ``--pycolmap`` pycolmap's line below it (``wall×``, ``cpu×``:
    its wall and CPU time over ours; the frames it was given, when a subset, on a line of their
    own); a ``*`` marks a figure that misses its bar."""
    head = (
        f"{'case':18} {'reg':>8} {'rot med':>8} {'rot max':>8} {'ctr med%':>9} {'focal%':>8} {'mean px':>8}"
        f" {'cal s':>7} {'cpu s':>7} {'wall×':>6} {'cpu×':>6}"
    )
    print(head)
    print("-" * len(head))
    for r in results:
        if "skipped" in r:
            print(f"{r['case']:18} skipped: {r['skipped']}")
            continue
        print(_row(r["case"], r))
        if "error" in r:
            print(f"{'':18} error: {r['error']}")
        py = r.get("pycolmap")
        if py is None:
            continue
        print(_row("  pycolmap", py))
        notes = [py["subset"]] if py["frames"] < py["frames_total"] else []
        notes += [py[k] for k in ("reason", "error") if k in py]
        for note in notes:
            print(f"{'':18} {note}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("bench/calibrate.json"))
    parser.add_argument("--datasets", type=Path, default=default_datasets())
    parser.add_argument("--only", action="append", help="case name (repeatable): " + ", ".join(c.name for c in CASES))
    parser.add_argument("--keep", type=Path, help="keep and reuse the workspaces under this folder")
    parser.add_argument("--options-file", type=Path, help="job options (JSON) for every case")
    parser.add_argument("--pycolmap", action="store_true", help="run pycolmap alone on the same frames too")
    parser.add_argument("--pycolmap-max-frames", type=int, default=PycolmapBench.max_frames, metavar="N")
    parser.add_argument("--pycolmap-max-features", type=int, default=PycolmapBench.max_features, metavar="N")
    args = parser.parse_args()
    unknown = set(args.only or []) - {c.name for c in CASES}
    if unknown:
        parser.error(f"unknown case(s) {sorted(unknown)}")
    options = JobOptions.model_validate_json(args.options_file.read_text()) if args.options_file else JobOptions()
    pycolmap = PycolmapBench(args.pycolmap_max_frames, args.pycolmap_max_features) if args.pycolmap else None
    if pycolmap is not None:
        try:
            pycolmap.config()  # the flags' ranges, checked before the first case runs
        except ValueError as e:
            parser.error(f"--pycolmap-max-frames / --pycolmap-max-features: {e}")
    import_s = import_stage()
    speed = machine_speed()
    results: list[dict[str, Any]] = []
    for case in CASES:
        if args.only and case.name not in args.only:
            continue
        if not (args.datasets / case.source).exists() or not (args.datasets / case.truth).exists():
            results.append({"case": case.name, "skipped": f"{args.datasets / case.source} not found"})
            continue
        results.append(bench_case(args.datasets, case, args.keep, options, pycolmap))
        skip = ("timings_s", "timings_cpu_s", "failures", "pycolmap")
        print(json.dumps({k: v for k, v in results[-1].items() if k not in skip}), flush=True)
    print_table(results)
    print(f"machine speed: {json.dumps(speed)}; the calibrate stage's import (not in cal s): {import_s} s")
    extra: dict[str, Any] = {"machine_speed": speed, "calibrate_import_s": import_s}
    if pycolmap is not None:
        extra["pycolmap"] = {"max_frames": pycolmap.max_frames, "max_features": pycolmap.max_features}
    write_results(args.out, results, note="2-core machine shared with other jobs: times are pessimistic", **extra)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
