"""Benchmark of the ``calibrate`` stage against ground truth (issue 3's bars): ingest + track +
calibrate on the shared data sets through :func:`worker.pipeline.runner.run_stage` (what the CLI
and the worker run), then the estimated cameras compared with the true ones:

- the estimated camera centres are similarity-aligned to the true ones (robust Umeyama,
  :func:`worker.pipeline.evaluate.compare_poses`), then per frame the rotation difference (deg)
  and the centre difference as % of the mean distance of the true centres from their centroid;
- the focal error (%) against the true focal length (the mean of fx and fy, as the import does);
- registered / total frames, mean reprojection error after the final adjustment, wall times.

Ground truth is matched to frames the way ``--cameras`` imports it
(:func:`worker.pipeline.camera_import.match_cameras`): by name for image sets, by the frame number
in the name for videos (``temple_ring_video_par.txt`` has one camera per decoded frame, with the
principal point of the 16 frames that were rotated 180°; ``synthetic_stele/gt`` is a COLMAP model).

    python -m worker.bench_calibrate --out bench/calibrate.json [--only NAME] [--keep DIR]

``--keep DIR`` keeps each case's workspace under ``DIR/<name>`` and reuses its ingest and track
outputs on the next run (calibrate always runs again), for quick iterations on the calibration.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from worker.bench import default_datasets, write_results
from worker.pipeline.camera_import import match_cameras
from worker.pipeline.colmap_io import read_model
from worker.pipeline.configs import JobOptions
from worker.pipeline.evaluate import compare_poses, focal_error, poses_by_name
from worker.pipeline.inputs import import_source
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
    index = read_json(root / "frames" / "index.json")
    width, height = int(index["width"]), int(index["height"])
    ref = match_cameras(truth, index["frames"], width, height, video=index.get("source") == "video").model
    est = read_model(root / "calibration")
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
    """Which of the issue's bars the result meets."""
    out: dict[str, bool] = {}
    for key, bar in bars.items():
        if key == "min_registered":
            out[key] = result.get("registered", 0) >= bar
        elif key == "focal_pct":
            out[key] = key in result and abs(result[key]) <= bar
        elif key == "max_s":
            out[key] = result.get("calibrate_s", float("inf")) <= bar
        else:
            out[key] = result.get(key, float("inf")) <= bar
    return out


def bench_case(datasets: Path, case: Case, keep: Path | None, options: JobOptions) -> dict[str, Any]:
    """Run ingest, track and calibrate on one case and evaluate it."""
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
            "ingest_s": round(t1 - t0, 3) if not ingest.skipped else None,
            "track_s": round(t2 - t1, 3) if not track.skipped else None,
        }
        cpu0 = time.process_time() + children_cpu_s()  # the forked children too
        try:
            report = run_stage(root, "calibrate", options, force=True).report
        except StageError as exc:
            result |= {"error": str(exc), "calibrate_s": round(time.perf_counter() - t2, 3)}
            result["bars_met"] = check_bars(result, case.bars)
            return result
        result |= {
            "calibrate_s": round(time.perf_counter() - t2, 3),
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
        result |= evaluate(root, datasets / case.truth)
        result["bars_met"] = check_bars(result, case.bars)
        return result
    finally:
        if keep is None:
            shutil.rmtree(root, ignore_errors=True)


def _cell(value: Any, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def print_table(results: list[dict[str, Any]]) -> None:
    """One line per case; a ``*`` marks a figure that misses its bar."""
    head = f"{'case':18} {'reg':>8} {'rot med':>8} {'rot max':>8} {'ctr med%':>9} {'focal%':>8} {'mean px':>8} {'cal s':>7}"
    print(head)
    print("-" * len(head))
    for r in results:
        if "skipped" in r:
            print(f"{r['case']:18} skipped: {r['skipped']}")
            continue
        met = r.get("bars_met", {})

        def mark(key: str, met: dict[str, bool] = met) -> str:
            return "*" if met.get(key) is False else " "

        reg = f"{r.get('registered', 0)}/{r['frames']}"
        print(
            f"{r['case']:18} {reg:>7}{mark('min_registered')}"
            f" {_cell(r.get('rot_med_deg'), '.3f'):>7}{mark('rot_med_deg')}"
            f" {_cell(r.get('rot_max_deg'), '.3f'):>8}"
            f" {_cell(r.get('centre_med_pct'), '.3f'):>8}{mark('centre_med_pct')}"
            f" {_cell(r.get('focal_pct'), '+.2f'):>7}{mark('focal_pct')}"
            f" {_cell(r.get('mean_px'), '.3f'):>7}{mark('mean_px')}"
            f" {_cell(r.get('calibrate_s'), '.1f'):>6}{mark('max_s')}"
        )
        if "error" in r:
            print(f"{'':18} error: {r['error']}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("bench/calibrate.json"))
    parser.add_argument("--datasets", type=Path, default=default_datasets())
    parser.add_argument("--only", action="append", help="case name (repeatable): " + ", ".join(c.name for c in CASES))
    parser.add_argument("--keep", type=Path, help="keep and reuse the workspaces under this folder")
    parser.add_argument("--options-file", type=Path, help="job options (JSON) for every case")
    args = parser.parse_args()
    unknown = set(args.only or []) - {c.name for c in CASES}
    if unknown:
        parser.error(f"unknown case(s) {sorted(unknown)}")
    options = JobOptions.model_validate_json(args.options_file.read_text()) if args.options_file else JobOptions()
    results: list[dict[str, Any]] = []
    for case in CASES:
        if args.only and case.name not in args.only:
            continue
        if not (args.datasets / case.source).exists() or not (args.datasets / case.truth).exists():
            results.append({"case": case.name, "skipped": f"{args.datasets / case.source} not found"})
            continue
        results.append(bench_case(args.datasets, case, args.keep, options))
        skip = ("timings_s", "timings_cpu_s", "failures")
        print(json.dumps({k: v for k, v in results[-1].items() if k not in skip}), flush=True)
    print_table(results)
    write_results(args.out, results, note="2-core machine shared with other jobs: times are pessimistic")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
