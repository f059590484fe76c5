"""``make bench`` (carve): the carve stage with true cameras, timed, with the silhouette and
occupancy measures, and end to end from the ring videos with our own cameras; writes one JSON file.

    python -m worker.bench_carve --out bench/carve.json [--datasets ../shared/datasets]
        [--only templeRing|dinoRing|stele|templeRing-video|dinoRing-video] [--own-cameras]

Cases:

* **silhouette IoU**: templeRing and dinoRing (image folders, true cameras from the par files),
  the default options, with and without the pre-carve, and the pre-carve alone (every pair of
  histograms counted as correlated and no mean-colour test, i.e. no colour test): the carved volume's silhouette against
  the object mask (threshold 0.19 on the black background, largest component, holes filled)
  in every frame, and separately in the frames not used by the colour test;
* **speed**: a 200 × 176 × 138 voxel box (the size in Sainz et al. 2003) around the dinoRing
  object, 12 views, with and without the silhouette pre-carve, and without it with 1000 passes
  over each slice (``slice_passes``);
* **stele sanity**: synthetic_stele/video.mp4 with its true cameras and the exposure stage's
  gains (with and without them; and with the histogram test alone, and stricter partner
  fractions), the box of gt/bbox.json grown by 10 % (floor just above the
  ground): the share of the true surface (gt/mesh_visible.ply vertices) inside or next to a solid
  voxel, and the share of the volume's surface voxels within two voxels of the true surface;
* **own cameras** (``--own-cameras`` runs only these): templeRing/temple_ring.mp4 and
  dinoRing/dino_ring.mp4 through the pipeline's own stages ``ingest → track → calibrate`` (our
  self-calibration, no ``--cameras``) ``→ crosscheck`` (off) ``→ exposure → carve`` (default
  options: box from the sparse points, silhouette pre-carve auto) ``→ mesh``, by
  :func:`worker.pipeline.runner.run_stage`; the mesh (``surface/surface.npz``) and the volume are
  projected with OUR calibrated cameras (``calibration/``) into every registered frame and
  compared with its object mask (mesh and cameras share one frame: no alignment). For
  comparison, the same decoded video frames with the TRUE cameras (``temple_ring_video_par.txt``,
  whose 16 frames rotated 180° carry their own principal point; ``dinoR_par.txt``), carved in the
  README box grown by 10 % and meshed the same way.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from worker.bench import default_datasets
from worker.pipeline import carve, exposure, mesh
from worker.pipeline.camera_import import import_cameras
from worker.pipeline.carving.render import SilhouetteRenderer, volume_silhouettes
from worker.pipeline.carving.views import CarveView
from worker.pipeline.carving.volume import Grid
from worker.pipeline.colmap_io import read_model, write_text
from worker.pipeline.configs import JobOptions
from worker.pipeline.configs.carve import CarveConfig
from worker.pipeline.configs.exposure import ExposureConfig
from worker.pipeline.configs.mesh import MeshConfig
from worker.pipeline.inputs import import_source
from worker.pipeline.registry import STAGE_NAMES
from worker.pipeline.runner import StageError, run_stage
from worker.pipeline.stage_io import read_calibration, read_frames
from worker.pipeline.workspace import Workspace, read_json

STELE_RESOLUTION = 160
"""Voxels along the stele box's longest axis in the sanity case."""

EVAL_THRESHOLD = 0.19
"""Object-mask threshold of the measure (the Middlebury silhouette recipe's)."""

# name, image folder, par file, tight bbox from the data set's README
RINGS: dict[str, tuple[str, str, tuple[tuple[float, float, float], tuple[float, float, float]]]] = {
    "templeRing": (
        "templeRing",
        "templeRing/templeR_par.txt",
        ((-0.023121, -0.038009, -0.091940), (0.078626, 0.121636, -0.017395)),
    ),
    "dinoRing": (
        "dinoRing",
        "dinoRing/dinoR_par.txt",
        ((-0.021897, 0.021126, -0.017845), (0.050897, 0.108227, 0.055495)),
    ),
}

# name → video, true cameras of its decoded frames (both relative to the datasets folder)
VIDEOS: dict[str, tuple[str, str]] = {
    "templeRing": ("templeRing/temple_ring.mp4", "templeRing/temple_ring_video_par.txt"),
    "dinoRing": ("dinoRing/dino_ring.mp4", "dinoRing/dinoR_par.txt"),
}


def _noop(_fraction: float, _message: str) -> None:
    return None


def gt_workspace(root: Path, source: Path, par: Path) -> None:
    """A workspace at ``root`` with ``frames/`` from the real ingest stage over ``source`` (a
    video or an image folder) and ``calibration/`` imported from the par file ``par``."""
    import_source(source, Workspace(root).input_dir)
    run_stage(root, "ingest")
    index = read_json(root / "frames" / "index.json")
    model = import_cameras(par, index["frames"], index["width"], index["height"], video=index["source"] == "video")
    write_text(model, root / "calibration")


def grown_box(
    box: tuple[tuple[float, ...], tuple[float, ...]], margin: float
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``box`` grown on each side by ``margin`` × its extent."""
    lo, hi = np.array(box[0]), np.array(box[1])
    pad = margin * (hi - lo)
    return tuple((lo - pad).tolist()), tuple((hi + pad).tolist())


def fitted_box(
    box: tuple[tuple[float, ...], tuple[float, ...]], dims: tuple[int, int, int], margin: float
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """A box of exactly ``dims`` cubic voxels (largest first) centred on ``box``, large enough to
    hold it grown by ``margin``."""
    lo, hi = (np.array(b) for b in grown_box(box, margin))
    size = float(np.max((hi - lo) / np.array(dims)))
    centre = 0.5 * (lo + hi)
    half = 0.5 * np.array(dims) * size
    return tuple((centre - half).tolist()), tuple((centre + half).tolist())


def posed_frames(root: Path) -> tuple[list[CarveView], list[NDArray[np.uint8]]]:
    """Every frame of the workspace ``root`` with a pose in ``calibration/`` (world frame, unit
    gains) and its (H, W, 3) uint8 BGR image."""
    index = read_frames(root)
    views = carve.posed_views(index, read_calibration(root), np.ones((len(index["frames"]), 3)))
    return views, carve.load_images(root, index, views)


def mask_scores(silhouettes: list[NDArray[np.bool_]], images: list[NDArray[np.uint8]]) -> list[float]:
    """IoU per view of the (H, W) bool ``silhouettes`` with the object masks of the BGR ``images``
    (:func:`~worker.pipeline.carving.silhouette.object_mask` at :data:`EVAL_THRESHOLD`: threshold
    on the dark background, largest component, holes filled)."""
    from worker.pipeline.carving.silhouette import iou, object_mask

    return [iou(s, object_mask(im, EVAL_THRESHOLD)) for s, im in zip(silhouettes, images, strict=True)]


def score_figures(scores: list[float], views: list[CarveView], used: set[int], prefix: str = "") -> dict[str, Any]:
    """Mean and min of the per-view ``scores``, the mean over the views whose frame index is not
    in ``used`` (those the colour test did not see), and the three worst views."""
    held = [s for v, s in zip(views, scores, strict=True) if v.index not in used]
    worst = sorted(zip(scores, (v.name for v in views), strict=True))[:3]
    return {
        f"{prefix}iou_mean": round(float(np.mean(scores)), 4),
        f"{prefix}iou_min": round(float(np.min(scores)), 4),
        f"{prefix}iou_mean_held_out": round(float(np.mean(held)), 4) if held else None,
        f"{prefix}iou_worst": [[name, round(score, 4)] for score, name in worst],
    }


def volume_silhouettes_world(volume: Path, views: list[CarveView]) -> list[NDArray[np.bool_]]:
    """(H, W) bool silhouettes of the solid voxels of ``volume`` (a ``carve/volume.npz``) in the
    world-frame ``views``: the grid lies in the box frame, so the views are turned into it
    (cam_from_box = cam_from_world · box_from_worldᵀ)."""
    with np.load(volume) as vol:
        occupancy = vol["occupancy"]
        grid = Grid(vol["box_min"], float(vol["voxel_size"]), tuple(int(d) for d in occupancy.shape))  # type: ignore[arg-type]
        box_from_world = np.asarray(vol["box_from_world"], np.float64) if "box_from_world" in vol.files else np.eye(3)
    boxed = [replace(v, R=v.R @ box_from_world.T) for v in views]
    return volume_silhouettes(occupancy, grid, boxed)


def mesh_silhouettes(surface: Path, views: list[CarveView]) -> list[NDArray[np.bool_]]:
    """(H, W) bool silhouettes of the triangle mesh ``surface`` (a ``surface/surface.npz``, world
    frame) in ``views``, rasterised by :class:`~worker.pipeline.carving.render.SilhouetteRenderer`
    (each triangle passed as a quad whose last corner repeats its third: the quad's second
    triangle is degenerate and covers no pixel)."""
    with np.load(surface) as z:
        vertices, faces = np.asarray(z["vertices"], np.float64), np.asarray(z["faces"], np.int64)
    if not views:
        return []
    quads = vertices[faces[:, [0, 1, 2, 2]]].astype(np.float32)  # (F, 4, 3)
    renderer = SilhouetteRenderer(quads, views[0].width, views[0].height)
    try:
        return [renderer.render(v) for v in views]
    finally:
        renderer.release()


def measure(root: Path, out: Path, per_frame: bool = False) -> dict[str, Any]:
    """Silhouette IoU of ``out/carve/volume.npz`` in every posed frame of the workspace ``root``
    (all frames, and the frames the colour test did not use); with ``out/surface/surface.npz``
    also that of the mesh (``mesh_`` figures); ``per_frame``: the mesh's (else the volume's) IoU
    of every frame too (``iou_per_frame``, by frame name)."""
    views, images = posed_frames(root)
    with np.load(out / "carve" / "volume.npz") as vol:
        used = set(vol["views"].tolist())
    scores = mask_scores(volume_silhouettes_world(out / "carve" / "volume.npz", views), images)
    result = {**score_figures(scores, views, used), "frames": len(scores)}
    if (out / "surface" / "surface.npz").is_file():
        mesh_scores = mask_scores(mesh_silhouettes(out / "surface" / "surface.npz", views), images)
        result |= score_figures(mesh_scores, views, used, "mesh_")
        scores = mesh_scores
    if per_frame:
        result["iou_per_frame"] = {v.name: round(x, 4) for v, x in zip(views, scores, strict=True)}
    return result


def carve_case(root: Path, cfg: CarveConfig, with_mesh: bool = False) -> dict[str, Any]:
    """Run the carve stage function on ``root`` with ``cfg`` (and, ``with_mesh``, the mesh stage
    function on its volume, default options, and the IoU of every frame); report figures plus the
    measure."""
    out = root / ".staging" / "carve-bench"
    shutil.rmtree(out, ignore_errors=True)
    t0, c0 = time.perf_counter(), time.process_time()
    report = carve.run(root, out, cfg, _noop)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if with_mesh:
        mesh.run(out, out, MeshConfig(), _noop)  # reads out/carve/volume.npz
    result = {
        "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3),
        "grid": report["grid"],
        "views": len(report["views"]),
        "silhouette": report["silhouette"]["used"],
        "sweeps": report["sweeps"],
        "converged": report["converged"],
        "carved_per_sweep": report["carved_per_sweep"],
        "occupancy_fraction": report["occupancy_fraction"],
        "time_s": report["time_s"],
        "device": report["device"],
        **measure(root, out, per_frame=with_mesh),
    }
    shutil.rmtree(out, ignore_errors=True)
    return result


def ring_cases(datasets: Path, name: str) -> list[dict[str, Any]]:
    """The silhouette cases of one Middlebury ring (and the speed cases on dinoRing)."""
    folder, par, box = RINGS[name]
    if not (datasets / par).is_file():
        return [{"case": name, "skipped": f"{datasets / par} not found"}]
    results = []
    root = Path(tempfile.mkdtemp(prefix="apadana-bench-carve-"))
    try:
        gt_workspace(root, datasets / folder, datasets / par)
        lo, hi = grown_box(box, 0.1)
        cases: list[tuple[str, dict[str, Any]]] = [
            ("silhouette on", {"silhouette": "on"}),
            ("silhouette off", {"silhouette": "off"}),
            (
                "silhouette pre-carve alone",
                {"silhouette": "on", "correlation_threshold": -1.0, "colour_threshold": 255.0},
            ),
        ]
        for label, opts in cases:
            cfg = CarveConfig.model_validate({"box_min": lo, "box_max": hi, **opts})
            results.append(report_case(f"{name} default, {label}", carve_case(root, cfg)))
        if name == "dinoRing":
            lo, hi = fitted_box(box, (200, 176, 138), 0.05)
            speed: list[tuple[str, dict[str, Any]]] = [
                ("silhouette on", {"silhouette": "on"}),
                ("silhouette off", {"silhouette": "off"}),
                ("silhouette off, 1000 passes per slice", {"silhouette": "off", "slice_passes": 1000}),
            ]
            for label, opts in speed:
                cfg = CarveConfig.model_validate({"box_min": lo, "box_max": hi, "views": 12, **opts})
                results.append(report_case(f"{name} 200x176x138, 12 views, {label}", carve_case(root, cfg)))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return results


def stage_timed(root: Path, name: str, options: JobOptions) -> tuple[dict[str, Any], float, float]:
    """Run stage ``name`` on ``root`` by :func:`run_stage` (forced); its report, wall and CPU s."""
    t0, c0 = time.perf_counter(), time.process_time()
    report = run_stage(root, name, options, force=True).report
    return report, round(time.perf_counter() - t0, 3), round(time.process_time() - c0, 3)


def own_camera_case(datasets: Path, name: str) -> list[dict[str, Any]]:
    """The ring video ``name`` end to end with our own cameras (module docstring), then the same
    decoded frames with the true cameras."""
    video, truth = VIDEOS[name]
    if not (datasets / video).is_file():
        return [{"case": f"{name} video", "skipped": f"{datasets / video} not found"}]
    results = []
    root = Path(tempfile.mkdtemp(prefix="apadana-bench-carve-own-"))
    try:
        import_source(datasets / video, Workspace(root).input_dir)
        options = JobOptions.model_validate({"crosscheck": {"enabled": False}})
        case: dict[str, Any] = {"stage_wall_s": {}, "stage_cpu_s": {}}
        for stage in STAGE_NAMES[: STAGE_NAMES.index("mesh") + 1]:
            try:
                report, wall, cpu = stage_timed(root, stage, options)
            except StageError as exc:
                case["error"] = f"{stage}: {exc}"
                break
            case["stage_wall_s"][stage], case["stage_cpu_s"][stage] = wall, cpu
            if stage == "calibrate":
                case |= {
                    "registered": report["registered"],
                    "reprojection_mean_px": report["reprojection"]["mean_px"],
                }
            elif stage == "carve":
                case |= {k: report[k] for k in ("grid", "box_source", "sweeps", "converged", "occupancy_fraction")}
                case |= {"views": len(report["views"]), "ground": report["ground"] is not None}
                case["silhouette"] = {k: report["silhouette"].get(k) for k in ("mode", "dark_background", "used")}
            elif stage == "mesh":
                case["faces"] = report["faces"]
        case["frames"] = len(read_frames(root)["frames"])
        if "error" not in case:
            case["registered_in_model"] = len(read_model(root / "calibration").images)
            case |= measure(root, root, per_frame=True)
        case["calibrate_wall_s"] = case["stage_wall_s"].get("calibrate")
        case["calibrate_cpu_s"] = case["stage_cpu_s"].get("calibrate")
        case["carve_wall_s"] = case["stage_wall_s"].get("carve")
        case["carve_cpu_s"] = case["stage_cpu_s"].get("carve")
        results.append(report_case(f"{name} video, our cameras, whole pipeline", case))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    if not (datasets / truth).is_file():
        return results
    root = Path(tempfile.mkdtemp(prefix="apadana-bench-carve-own-"))
    try:
        gt_workspace(root, datasets / video, datasets / truth)
        lo, hi = grown_box(RINGS[name][2], 0.1)
        cfg = CarveConfig.model_validate({"box_min": lo, "box_max": hi})
        results.append(report_case(f"{name} video, true cameras, box + 10 %", carve_case(root, cfg, with_mesh=True)))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return results


def stele_measure(out: Path, mesh: NDArray[np.float64], ground_z: float) -> dict[str, Any]:
    """Occupancy sanity of ``out/carve/volume.npz`` against the true surface points ``mesh`` (N, 3):
    the share of them in or next to a solid voxel; of the surface voxels more than 3 voxels above
    the ground (which is a true surface too, but not in the mesh), the share within 2 voxels of
    the mesh and the 90th percentile of their distance to it."""
    from scipy import ndimage
    from scipy.spatial import cKDTree

    vol = np.load(out / "carve" / "volume.npz")
    occ = vol["occupancy"].astype(bool)
    s = float(vol["voxel_size"])
    ijk = np.floor((mesh - vol["box_min"]) / s).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < np.array(occ.shape)), axis=1)
    near = ndimage.binary_dilation(occ, np.ones((3, 3, 3), dtype=bool))
    covered = np.zeros(len(mesh), dtype=bool)
    covered[inside] = near[ijk[inside, 0], ijk[inside, 1], ijk[inside, 2]]
    surface = occ & ~ndimage.binary_erosion(occ, border_value=0)
    centres = vol["box_min"] + (np.argwhere(surface) + 0.5) * s
    centres = centres[centres[:, 2] > ground_z + 3 * s]  # the ground itself is a true surface
    dist, _ = cKDTree(mesh).query(centres)
    return {
        "truth_covered": round(float(covered.mean()), 4),
        "surface_voxels_within_2_voxels": round(float(np.mean(dist <= 2 * s)), 4),
        "surface_voxel_distance_p90_voxels": round(float(np.percentile(dist, 90) / s), 2),
    }


def stele_cases(datasets: Path) -> list[dict[str, Any]]:
    """The synthetic stele: its video, the true cameras, the tracks and exposure stages."""
    folder = datasets / "synthetic_stele"
    if not (folder / "gt" / "images.txt").is_file():
        return [{"case": "synthetic_stele", "skipped": f"{folder / 'gt'} not found"}]
    from worker.pipeline.mesh_quality import load_ply

    bbox = read_json(folder / "gt" / "bbox.json")
    lo, hi = grown_box((tuple(bbox["min"]), tuple(bbox["max"])), 0.1)
    lo = (lo[0], lo[1], float(bbox["ground_z"]) + 0.005)
    mesh = load_ply(folder / "gt" / "mesh_visible.ply")[0]
    results = []
    root = Path(tempfile.mkdtemp(prefix="apadana-bench-carve-"))
    try:
        gt_workspace(root, folder / "video.mp4", folder / "gt")
        run_stage(root, "track")
        exposure.run(root, root, ExposureConfig(), _noop)  # writes root/exposure/
        histograms_only = {"colour_threshold": 255.0}
        partners = {"partner_fraction": 0.6, "min_consistent_fraction": 0.6}
        for gains, opts in ((True, {}), (True, histograms_only), (True, partners), (False, {})):
            if not gains:
                shutil.rmtree(root / "exposure")
            cfg = CarveConfig.model_validate({"box_min": lo, "box_max": hi, "resolution": STELE_RESOLUTION, **opts})
            out = root / ".staging" / "carve-bench"
            shutil.rmtree(out, ignore_errors=True)
            t0, c0 = time.perf_counter(), time.process_time()
            report = carve.run(root, out, cfg, _noop)
            case = {
                "wall_s": round(time.perf_counter() - t0, 3),
                "cpu_s": round(time.process_time() - c0, 3),
                **{
                    k: report[k]
                    for k in (
                        "grid",
                        "sweeps",
                        "converged",
                        "carved_per_sweep",
                        "occupancy_fraction",
                        "colour_threshold",
                    )
                },
                "exposure_gains": report["exposure_gains"],
                "silhouette": report["silhouette"]["used"],
                "time_s": report["time_s"],
                **stele_measure(out, mesh, float(bbox["ground_z"])),
            }
            label = f"synthetic_stele video, true cameras, gains {'on' if gains else 'off'}"
            results.append(report_case(label + (f", {opts}" if opts else ", default options"), case))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return results


def report_case(label: str, figures: dict[str, Any]) -> dict[str, Any]:
    """``{"case": label, **figures}``, printed as one line."""
    case = {"case": label, **figures}
    print(json.dumps({k: v for k, v in case.items() if k not in ("carved_per_sweep", "iou_per_frame")}), flush=True)
    return case


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("bench/carve.json"))
    parser.add_argument("--datasets", type=Path, default=default_datasets())
    own = ("templeRing-video", "dinoRing-video")
    parser.add_argument("--only", choices=("templeRing", "dinoRing", "stele", *own), action="append")
    parser.add_argument("--own-cameras", action="store_true", help="only the video cases with our own cameras")
    args = parser.parse_args()
    results: list[dict[str, Any]] = []
    machine = {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "note": "2 cores shared with other jobs: wall times are pessimistic; cpu_s is the process's CPU time (llvmpipe's threads included)",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    names = args.only or (list(own) if args.own_cameras else ["templeRing", "dinoRing", "stele", *own])
    for name in names:
        if name == "stele":
            results += stele_cases(args.datasets)
        elif name in own:
            results += own_camera_case(args.datasets, name.removesuffix("-video"))
        else:
            results += ring_cases(args.datasets, name)
        args.out.write_text(json.dumps({"machine": machine, "results": results}, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
