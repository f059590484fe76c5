"""The ``crosscheck`` stage: pycolmap as an independent referee of our calibration.

COLMAP (Schönberger & Frahm, "Structure-from-Motion Revisited", CVPR 2016), through pycolmap, is
run on the key-frames alone and on its own — SIFT features, exhaustive matching for small sets
(else each key-frame against its ``overlap`` successors, wrapping round to close a ring), incremental
mapping with one shared camera (``SIMPLE_RADIAL`` or ``RADIAL``, principal point fixed at the image
centre, focal length from COLMAP's default prior of 1.2 × the larger image side) — and nothing of
ours is given to it. Its model is then aligned to ours by a robust similarity of the camera
centres over the key-frames both registered (RANSAC over Umeyama, :func:`evaluate.compare_poses`)
and the two are reported side by side: registered key-frames, rotation and centre differences,
focal ratio, mean reprojection errors and run times.

pycolmap fails on some inputs (textureless objects, near-orthographic views: it registers only a
few of the dinoRing frames): the report then says so (``pycolmap.ok`` false, with the reason)
and the job goes on. A disagreement beyond :class:`CrosscheckConfig`'s limits adds a line to the
report's ``warnings``, or with ``gate`` fails the stage (:class:`StageError`), before the
expensive stages run on a bad calibration.

Outputs: ``crosscheck/model/`` (pycolmap's best model, COLMAP text, images named by frame
``name``, written by :func:`colmap_io.write_text`) and ``crosscheck/comparison.json`` (the
report plus per-key-frame differences and the registered names).
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from worker.pipeline.colmap_io import Model, from_pycolmap, write_text
from worker.pipeline.configs.crosscheck import CrosscheckConfig
from worker.pipeline.evaluate import compare_poses, poses_by_name
from worker.pipeline.registry import ProgressFn
from worker.pipeline.runner import StageError
from worker.pipeline.stage_io import read_calibration, read_frames
from worker.pipeline.workspace import read_json, write_json_atomic

MIN_KEYPOINTS = 100
"""Below this median number of SIFT features per key-frame, a failed reconstruction is put down
to the images (blank, blurred, textureless) in the report."""


@dataclasses.dataclass(frozen=True)
class KeyFrame:
    """One key-frame: its index in ``frames/index.json``, ``file`` (PNG in ``frames/``) and ``name``."""

    index: int
    file: str
    name: str


class PycolmapError(RuntimeError):
    """pycolmap raised on the input (reported, never failing the job)."""


@contextmanager
def _step(what: str) -> Iterator[None]:
    """Turn any exception of pycolmap inside into a :class:`PycolmapError` naming ``what``
    (progress callbacks stay outside, so that a cancellation is not mistaken for one)."""
    try:
        yield
    except Exception as e:  # COLMAP raises plain RuntimeError/ValueError on degenerate input
        raise PycolmapError(f"pycolmap failed in {what}: {e}") from e


@dataclasses.dataclass
class PycolmapResult:
    """What the pycolmap run gave: the best model (``None`` when none), in our :class:`Model`
    form with images renamed to frame names, and the figures of the run."""

    model: Model | None
    figures: dict[str, Any]


# --------------------------------------------------------------------------------------------
# inputs


def select_keyframes(
    frames: Sequence[dict[str, Any]], calibrate_report: dict[str, Any] | None, cfg: CrosscheckConfig
) -> tuple[list[KeyFrame], str]:
    """The key-frames to reconstruct and where they came from.

    ``calibrate_report["keyframes"]`` may list frame indices or dicts with an ``"index"`` (or,
    failing that, a ``"name"``) key; without it every ``fallback_step``-th frame is taken.
    Unknown entries are ignored; more than ``max_images`` are thinned evenly.
    """
    by_name = {str(f["name"]): int(f["index"]) for f in frames}
    listed = (calibrate_report or {}).get("keyframes")
    indices: list[int] = []
    source = ""
    if isinstance(listed, list) and listed:
        for entry in listed:
            value = entry.get("index", by_name.get(str(entry.get("name")))) if isinstance(entry, dict) else entry
            if isinstance(value, (int, np.integer)) and not isinstance(value, bool) and 0 <= value < len(frames):
                indices.append(int(value))
        source = "reports/calibrate.json"
    if not indices:
        step = cfg.fallback_step or max(1, math.ceil(len(frames) / cfg.max_images))
        indices = list(range(0, len(frames), step))
        source = f"one frame in {step} (no key-frame list in reports/calibrate.json)"
    indices = sorted(set(indices))
    if len(indices) > cfg.max_images:
        pick = np.unique(np.round(np.linspace(0, len(indices) - 1, cfg.max_images)).astype(int))
        indices = [indices[k] for k in pick]
        source += f", thinned to {len(indices)}"
    by_index = {int(f["index"]): f for f in frames}
    return [KeyFrame(i, str(by_index[i]["file"]), str(by_index[i]["name"])) for i in indices], source


def mean_reprojection_error(model: Model) -> float | None:
    """Mean distance (px) between each observed keypoint and the projection of its 3D point,
    over every observation of the model; ``None`` when it has no observations."""
    errors = []
    for im in model.images.values():
        ids = im.point3d_ids
        keep = np.array([int(p) in model.points for p in ids], dtype=bool) if len(ids) else np.zeros(0, bool)
        if not keep.any():
            continue
        xyz = np.array([model.points[int(p)].xyz for p in ids[keep]])
        uv = model.cameras[im.camera_id].project(xyz @ im.R.T + im.t)
        errors.append(np.linalg.norm(uv - im.xy[keep], axis=1))
    return float(np.mean(np.concatenate(errors))) if errors else None


def _median_focal(model: Model, names: set[str]) -> float | None:
    """Median focal length (px) of the cameras of the named images of ``model``."""
    fs = [model.cameras[im.camera_id].f for im in model.images.values() if im.name in names]
    return float(np.median(fs)) if fs else None


# --------------------------------------------------------------------------------------------
# pycolmap


@contextmanager
def _quiet_pycolmap() -> Iterator[None]:
    """Keep COLMAP's glog output to errors while inside."""
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def _link_images(keyframes: Sequence[KeyFrame], frames_dir: Path, image_dir: Path) -> None:
    """Put the key-frame PNGs into ``image_dir`` (symbolic links, copies where links fail)."""
    image_dir.mkdir(parents=True)
    for kf in keyframes:
        src = (frames_dir / kf.file).resolve()
        if not src.is_file():
            raise StageError(f"key-frame {kf.index} ({kf.file}) is missing from frames/")
        try:
            os.symlink(src, image_dir / kf.file)
        except OSError:
            shutil.copy2(src, image_dir / kf.file)


def _write_pairs(path: Path, files: Sequence[str], overlap: int) -> int:
    """Write the match list ``name1 name2`` per line: each image with its ``overlap``
    successors, indices taken modulo the count so that the last images pair with the first
    (a closed ring); returns the number of pairs."""
    n = len(files)
    pairs = {tuple(sorted((i, (i + d) % n))) for i in range(n) for d in range(1, min(overlap, n - 1) + 1)}
    path.write_text("".join(f"{files[i]} {files[j]}\n" for i, j in sorted(pairs)))
    return len(pairs)


def _mapping_options(cfg: CrosscheckConfig, refine_distortion: bool) -> Any:
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = cfg.seed
    options.mapper.random_seed = cfg.seed
    options.triangulation.random_seed = cfg.seed
    options.min_model_size = 3
    options.ba_refine_principal_point = False
    options.ba_refine_focal_length = True
    options.ba_refine_extra_params = refine_distortion
    options.mapper.abs_pose_refine_extra_params = refine_distortion
    return options


def run_pycolmap(
    keyframes: Sequence[KeyFrame], frames_dir: Path, cfg: CrosscheckConfig, progress: ProgressFn
) -> PycolmapResult:
    """Reconstruct the key-frames with pycolmap alone (see the module docstring); never raises
    on a reconstruction failure: ``model`` is then ``None`` and ``figures["reason"]`` says why."""
    files = [kf.file for kf in keyframes]
    name_of = {kf.file: kf.name for kf in keyframes if kf.name and not any(c.isspace() for c in kf.name)}
    figures: dict[str, Any] = {"images": len(files)}
    if len(files) < 2:
        return PycolmapResult(None, {**figures, "reason": f"only {len(files)} key-frame(s): nothing to match"})
    pycolmap.set_random_seed(cfg.seed)
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="apadana-crosscheck-") as tmp, _quiet_pycolmap():
        work = Path(tmp)
        database, images = work / "database.db", work / "images"
        _link_images(keyframes, frames_dir, images)
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = cfg.camera_model
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.sift.max_num_features = cfg.max_features
        progress(0.1, f"pycolmap: SIFT features of {len(files)} key-frames")
        t0 = time.perf_counter()
        with _step("feature extraction"):
            pycolmap.extract_features(
                database,
                images,
                image_names=files,
                camera_mode=pycolmap.CameraMode.SINGLE,
                reader_options=reader,
                extraction_options=extraction,
            )
        t1 = time.perf_counter()
        progress(0.35, "pycolmap: matching")
        verification = pycolmap.TwoViewGeometryOptions()
        verification.ransac.random_seed = cfg.seed
        if len(files) <= cfg.exhaustive_max_images:
            figures["matching"] = "exhaustive"
            with _step("exhaustive matching"):
                pycolmap.match_exhaustive(database, verification_options=verification)
        else:
            pairs_path = work / "pairs.txt"
            n_pairs = _write_pairs(pairs_path, files, cfg.overlap)
            figures["matching"] = f"sequential ring, overlap {cfg.overlap} ({n_pairs} pairs)"
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = str(pairs_path)
            with _step("sequential matching"):
                pycolmap.match_image_pairs(database, pairing_options=pairing, verification_options=verification)
        t2 = time.perf_counter()
        with _step("reading its database"), pycolmap.Database.open(str(database)) as db:
            keypoints = [int(db.num_keypoints_for_image(im.image_id)) for im in db.read_all_images()]
            _pairs, inliers = db.read_two_view_geometry_num_inliers()
        figures["keypoints_median"] = int(np.median(keypoints)) if keypoints else 0
        figures["verified_pairs"] = int(sum(n >= verification.min_num_inliers for n in inliers))
        attempts: list[dict[str, Any]] = []
        best: tuple[tuple[int, float], Any, bool] | None = None
        for refine_distortion in (True, False) if cfg.retry_without_distortion else (True,):
            progress(0.6 if refine_distortion else 0.8, "pycolmap: incremental mapping")
            out_dir = work / f"sparse-{len(attempts)}"
            out_dir.mkdir()
            try:
                with _step("incremental mapping"):
                    models = pycolmap.incremental_mapping(
                        database, images, out_dir, options=_mapping_options(cfg, refine_distortion)
                    )
                    scored = [
                        ((int(r.num_reg_images()), -float(r.compute_mean_reprojection_error())), r)
                        for r in models.values()
                    ]
            except PycolmapError as e:
                attempts.append({"refine_distortion": refine_distortion, "error": str(e)})
                continue
            sizes = sorted((score[0] for score, _r in scored), reverse=True)
            attempts.append({"refine_distortion": refine_distortion, "models": len(models), "registered": sizes})
            for score, rec in scored:
                if best is None or score > best[0]:
                    best = (score, rec, refine_distortion)
            if best is not None and best[0][0] == len(files):
                break
        t3 = time.perf_counter()
        figures["attempts"] = attempts
        figures["times_s"] = {"extract": round(t1 - t0, 3), "match": round(t2 - t1, 3), "map": round(t3 - t2, 3)}
        figures["wall_time_s"] = round(time.perf_counter() - t_start, 3)
        if best is None:
            if figures["keypoints_median"] < MIN_KEYPOINTS:
                why = f"too few SIFT features (median {figures['keypoints_median']} per key-frame)"
            elif figures["verified_pairs"] == 0:
                why = "no pair of key-frames could be matched and verified"
            else:
                why = "incremental mapping found no initial pair or could not grow a model"
            reason = f"no model: {why}"
            return PycolmapResult(None, {**figures, "reason": reason})
        _score, rec, refined = best
        with _step("reading its model"):
            model = from_pycolmap(rec)
            cam = next(iter(rec.cameras.values()))
    renamed = {iid: dataclasses.replace(im, name=name_of.get(im.name, im.name)) for iid, im in model.images.items()}
    model = dataclasses.replace(model, images=renamed)
    figures.update(
        registered=len(model.images),
        points=len(model.points),
        camera={"model": cam.model.name, "params_colmap": [float(p) for p in cam.params]},
        distortion_refined=refined,
    )
    return PycolmapResult(model, figures)


# --------------------------------------------------------------------------------------------
# the stage


def _judge(comparison: dict[str, Any], cfg: CrosscheckConfig) -> list[str]:
    """Human-readable lines for each figure beyond its limit."""
    n = comparison["common"]
    lines = []
    rot = comparison["rotation_deg"]["median"]
    if rot > cfg.max_rotation_deg:
        lines.append(
            f"cross-check: camera rotations differ from pycolmap's by {rot:.2f}° (median over {n} key-frames; "
            f"limit {cfg.max_rotation_deg:g}°)"
        )
    centre = comparison["centre_pct"]["median"]
    if centre > cfg.max_centre_pct:
        lines.append(
            f"cross-check: camera centres differ from pycolmap's by {centre:.2f} % of the scene size "
            f"(median over {n} key-frames; limit {cfg.max_centre_pct:g} %)"
        )
    ratio = comparison.get("focal_ratio")
    if cfg.max_focal_pct is not None and ratio is not None and abs(ratio - 1.0) * 100 > cfg.max_focal_pct:
        lines.append(f"cross-check: pycolmap's focal length is {ratio:.3f} × ours (limit ±{cfg.max_focal_pct:g} %)")
    return lines


def run(root: Path, out: Path, cfg: CrosscheckConfig, progress: ProgressFn) -> dict[str, Any]:
    """Reconstruct the key-frames with pycolmap and compare with ``calibration/`` (module docstring)."""
    folder = out / "crosscheck"
    folder.mkdir(parents=True, exist_ok=True)
    if not cfg.enabled:
        report: dict[str, Any] = {"skipped": "disabled", "warnings": []}
        write_json_atomic(folder / "comparison.json", report)
        return report
    progress(0.0, "reading the calibration")
    frames = read_frames(root)["frames"]
    ours = read_calibration(root)
    calib_path = root / "reports" / "calibrate.json"
    calib_report = read_json(calib_path) if calib_path.is_file() else None
    keyframes, source = select_keyframes(frames, calib_report, cfg)
    names = [kf.name for kf in keyframes]
    key_names = set(names)

    ours_names = sorted(key_names & {im.name for im in ours.images.values()})
    ours_figures = {
        "mode": (calib_report or {}).get("mode", "calibrated"),
        "registered": len(ours_names),
        "focal": _median_focal(ours, key_names),
        "mean_reprojection_error_px": mean_reprojection_error(ours),
        "wall_time_s": (calib_report or {}).get("wall_time_s"),
    }

    try:
        result = run_pycolmap(keyframes, root / "frames", cfg, progress)
    except PycolmapError as e:  # pycolmap's failures must not fail the job
        result = PycolmapResult(None, {"images": len(keyframes), "reason": str(e)})
    progress(0.9, "comparing")
    py = result.figures
    warnings: list[str] = []
    comparison: dict[str, Any] | None = None
    per_image: list[dict[str, Any]] = []
    py_names: list[str] = []
    if result.model is not None:
        write_text(result.model, folder / "model")
        py_names = sorted(key_names & {im.name for im in result.model.images.values()})
        py["focal"] = _median_focal(result.model, key_names)
        py["mean_reprojection_error_px"] = mean_reprojection_error(result.model)
        if len(py_names) < cfg.min_common_frames:
            py["reason"] = f"pycolmap registered only {len(py_names)} of {len(keyframes)} key-frames"
    py["ok"] = result.model is not None and len(py_names) >= cfg.min_common_frames
    common = sorted(set(ours_names) & set(py_names))
    if not py["ok"]:
        warnings.append(f"cross-check not possible: {py['reason']}")
    elif len(common) < cfg.min_common_frames:
        warnings.append(
            f"cross-check not possible: only {len(common)} key-frames registered by both calibrations "
            f"(needs {cfg.min_common_frames})"
        )
    else:
        assert result.model is not None
        est, ref = poses_by_name(result.model), poses_by_name(ours)
        full = compare_poses({n: est[n] for n in common}, {n: ref[n] for n in common}, robust=True)
        per_image = full.pop("per_image")
        comparison = full
        if py["focal"] and ours_figures["focal"]:
            comparison["focal_ratio"] = py["focal"] / ours_figures["focal"]
        problems = _judge(comparison, cfg)
        comparison["agree"] = not problems
        if problems and cfg.gate:
            raise StageError("quality gate failed: " + "; ".join(problems))
        warnings.extend(problems)

    report = {
        "keyframes": {"count": len(keyframes), "source": source},
        "ours": ours_figures,
        "pycolmap": {"ok": py.pop("ok"), **py},
        "comparison": comparison,
        "warnings": warnings,
    }
    details = {
        **report,
        "keyframe_names": names,
        "registered_names": {"ours": ours_names, "pycolmap": py_names},
        "per_image": per_image,
    }
    write_json_atomic(folder / "comparison.json", details)
    progress(1.0, "done")
    return report
