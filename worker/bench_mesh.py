"""``make bench`` (mesh, colour, export): speed and quality of the last three stages; one JSON file.

    python -m worker.bench_mesh --out bench/mesh.json [--datasets ../shared/datasets] [--work DIR]

Cases:

* **surface_nets_sphere**: SurfaceNets (Gibson 1998) of a voxelised sphere of radius 104 voxels
  in a 212³ grid (≈ 408 k faces), best of three runs;
* **synthetic_stele**: the whole pipeline ``ingest → … → export`` on ``video.mp4`` with the true
  cameras (``--cameras gt/``), the carving box from ``gt/bbox.json`` grown by 10 % (its floor
  just above the ground, z = 0, which the truth leaves open; the box the carve would take from the
  1.5 k tracks triangulated by the true cameras is looser and 9° off the stele's axes, see
  docs/stages.md §6; ``worker.bench_pipeline`` measures the automatic box with our cameras). The
  mesh is measured against ``gt/mesh.ply`` (:func:`worker.pipeline.mesh_quality.compare_meshes`:
  accuracy p90 as % of the box diagonal, completeness on ``gt/mesh_visible.ply``, F-score at 2 %;
  samples of both surfaces below 14 mm dropped: the carved solid's closing face), the vertex
  colours against ``gt/mesh_shaded.ply`` after one global gain per channel (vertices some frame
  saw), with the exposure gains and without;
* **stele_from_gt_volume**: the same mesh, colour and export stages over the true mesh voxelised
  on the same grid (what the last three stages do with a perfect carving), and over a finer
  grid (360 voxels along z, over ``gt/bbox.json`` grown by 10 %, floor just above the ground) whose
  mesh has ≈ 400 k faces, for the speed and size bars (SurfaceNets ≤ 1 s, colouring ≤ 2 s, Draco
  GLB ≤ 3 bytes per face).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from worker.bench import default_datasets
from worker.pipeline import colour, export, mesh
from worker.pipeline.configs import JobOptions
from worker.pipeline.configs.colour import ColourConfig
from worker.pipeline.configs.export import ExportConfig
from worker.pipeline.configs.mesh import MeshConfig
from worker.pipeline.inputs import import_known_cameras, import_source
from worker.pipeline.mesh_quality import colour_error, compare_meshes, load_ply, voxelise
from worker.pipeline.registry import STAGE_NAMES
from worker.pipeline.runner import StageError, run_stage
from worker.pipeline.workspace import Workspace, read_json

LINKED = ("input", "frames", "tracks", "calibration", "exposure", "provenance.json")
"""What a case folder borrows from the pipeline's workspace (by symbolic link)."""


def _noop(fraction: float, message: str) -> None:
    pass


def sphere_case() -> dict[str, Any]:
    """SurfaceNets of a voxelised sphere with about 408 k faces, timed (best of three)."""
    n, r = 212, 104.0
    g = np.indices((n, n, n), dtype=np.float32) - (n - 1) / 2
    occ = np.sum(g * g, axis=0) <= r * r
    times, net = [], None
    for _ in range(3):
        t0 = time.perf_counter()
        net = mesh.surface_net(occ)
        times.append(time.perf_counter() - t0)
    assert net is not None
    d = np.linalg.norm(net.vertices - (n - 1) / 2, axis=1) - r
    return {
        "grid": [n, n, n],
        "faces": len(net.faces),
        "vertices": len(net.vertices),
        "surface_net_s": round(min(times), 3),
        "surface_net_s_runs": [round(t, 3) for t in times],
        "closed_manifold": mesh.topology(net.faces, len(net.vertices))["closed_manifold"],
        "radius_error_voxels": {"mean": round(float(d.mean()), 4), "max_abs": round(float(np.abs(d).max()), 4)},
    }


def pipeline_workspace(root: Path, stele: Path, box: tuple[list[float], list[float]]) -> dict[str, Any]:
    """Run ``ingest … carve`` on the stele video with its true cameras into ``root``, carving in
    ``box``; returns each stage's wall time (of its last real run) and, if a stage failed, its error."""
    ws = Workspace(root)
    if not ws.input_dir.exists():  # a kept workspace (--work) is reused: done stages are skipped
        import_source(stele / "video.mp4", ws.input_dir)
        import_known_cameras(stele / "gt", ws.input_dir)
    options = JobOptions.model_validate(
        {"crosscheck": {"enabled": False}, "carve": {"box_min": box[0], "box_max": box[1]}}
    )
    out: dict[str, Any] = {"stage_wall_s": {}}
    for name in STAGE_NAMES[: STAGE_NAMES.index("carve") + 1]:
        try:
            report = run_stage(root, name, options).report
        except StageError as e:
            out["error"] = f"{name}: {e}"
            break
        out["stage_wall_s"][name] = report.get("wall_time_s")
    return out


def case_folder(base: Path, name: str, workspace: Path) -> Path:
    """A folder that links the workspace's inputs, where one variant of the last stages runs."""
    folder = base / name
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    for rel in LINKED:
        if (workspace / rel).exists():
            (folder / rel).symlink_to(workspace / rel)
    return folder


def gt_volume(
    folder: Path, truth: tuple[Any, Any], like: Path | None, box: tuple[list[float], list[float]], res: int
) -> None:
    """``carve/volume.npz`` in ``folder``: the true mesh voxelised on the grid of the volume
    ``like`` (or, without one, on ``res`` voxels along the box's longest axis)."""
    vertices = np.asarray(truth[0], np.float64)
    extra: dict[str, Any] = {}
    if like is not None:
        with np.load(like) as z:
            world = np.asarray(z["world_from_voxel"], np.float64)
            shape = tuple(int(s) for s in z["occupancy"].shape)
            if "box_from_world" in z.files:  # a box standing on the ground: voxelise in its frame
                rotation = np.asarray(z["box_from_world"], np.float64)
                vertices = vertices @ rotation.T
                extra = {k: z[k] for k in ("box_from_world", "floor_on_ground") if k in z.files}
    else:
        lo, hi = np.array(box[0]), np.array(box[1])
        size = float(np.max(hi - lo)) / res
        shape = tuple(int(s) for s in np.ceil((hi - lo) / size))
        world = np.diag([size, size, size, 1.0])
        world[:3, 3] = lo + 0.5 * size
    size = float(np.linalg.norm(world[:3, 0]))
    origin = world[:3, 3]  # the centre of voxel (0, 0, 0), world
    if extra:
        origin = np.asarray(extra["box_from_world"], np.float64) @ origin
    occ = voxelise(vertices, truth[1], origin, size, shape)  # type: ignore[arg-type]
    (folder / "carve").mkdir(parents=True, exist_ok=True)
    np.savez(folder / "carve" / "volume.npz", occupancy=occ, world_from_voxel=world, **extra)


def last_stages(folder: Path, stele: Path, floor_z: float, exposure_off: bool = True) -> dict[str, Any]:
    """Run mesh, colour (with exposure gains, and without) and export in ``folder``; measure."""
    out: dict[str, Any] = {}
    gt_v, gt_f, _ = load_ply(stele / "gt" / "mesh.ply")
    vis_v, vis_f, _ = load_ply(stele / "gt" / "mesh_visible.ply")
    shaded_v, shaded_f, shaded_c = load_ply(stele / "gt" / "mesh_shaded.ply")
    assert shaded_c is not None
    bbox = read_json(stele / "gt" / "bbox.json")
    rep = mesh.run(folder, folder, MeshConfig(), _noop)
    out["mesh"] = {k: rep[k] for k in ("volume_shape", "vertices", "faces", "topology", "time_s")}
    with np.load(folder / "surface" / "surface.npz") as z:
        v, f = z["vertices"], z["faces"]
    out["geometry"] = compare_meshes(
        v, f, gt_v, gt_f, np.array(bbox["min"]), np.array(bbox["max"]), completeness_mesh=(vis_v, vis_f), min_z=floor_z
    )
    variants = [("exposure_on", True)] + ([("exposure_off", False)] if exposure_off else [])
    for key, use in reversed(variants):  # "on" last, so that export takes its colours
        rep = colour.run(folder, folder, ColourConfig(use_exposure=use), _noop)
        with np.load(folder / "colour" / "colour.npz") as z:
            colors, seen = z["colors"], z["seen"]
        err = colour_error(v, colors, shaded_v, shaded_c, shaded_f, 0.02 * bbox["diagonal"], seen > 0)
        out[f"colour_{key}"] = {
            "error": err,
            "report": {k: rep[k] for k in ("backend", "views_with_gain", "unseen_vertices", "time_s")},
        }
    rep = export.run(folder, folder, ExportConfig(), _noop)
    out["export"] = {k: rep[k] for k in ("files", "draco_bytes_per_face", "coarse_faces", "time_s")}
    return out


def bars(sphere: dict[str, Any], stele: dict[str, Any]) -> dict[str, Any]:
    """The issue's bars, each with the measured value and whether it passes."""
    out: dict[str, Any] = {}

    def bar(name: str, value: float | None, limit: float, upper: bool = True) -> None:
        ok = value is not None and (value <= limit if upper else value >= limit)
        out[name] = {"value": value, "limit": limit, "pass": ok}

    bar("surface_nets_410k_faces_s", sphere["surface_net_s"], 1.0)
    dense = stele.get("gt_volume_dense", {})
    if "mesh" in dense:
        bar("surface_nets_stele_dense_s", dense["mesh"]["time_s"]["surface_net"], 1.0)
        bar("colouring_stele_dense_s", dense["colour_exposure_on"]["report"]["time_s"]["total"], 2.0)
        bar("draco_bytes_per_face_stele_dense", dense["export"]["draco_bytes_per_face"], 3.0)
    for key in ("carved", "gt_volume"):
        case = stele.get(key, {})
        if "geometry" not in case:
            continue
        g = case["geometry"]
        bar(f"{key}_accuracy_p90_pct", g["accuracy"]["p90_pct"], 1.0)
        bar(f"{key}_completeness_2pct", g["completeness_pct"]["2%"], 90.0, upper=False)
        bar(f"{key}_fscore_2pct", g["fscore_pct"]["2%"], 90.0, upper=False)
        bar(f"{key}_colour_error_exposure_on", case["colour_exposure_on"]["error"]["mean_abs"], 10.0)
        if "colour_exposure_off" in case:
            bar(f"{key}_colour_error_exposure_off", case["colour_exposure_off"]["error"]["mean_abs"], 10.0)
    return out


def stele_cases(stele: Path, work: Path) -> dict[str, Any]:
    """The synthetic_stele cases (module docstring)."""
    bbox = read_json(stele / "gt" / "bbox.json")
    lo, hi = np.array(bbox["min"]), np.array(bbox["max"])
    pad = 0.1 * (hi - lo)
    floor_z = 0.004  # just above the ground: the carved solid is closed there, the truth is open
    box = ([*(lo - pad)[:2].tolist(), floor_z], (hi + pad).tolist())
    root = work / "workspace"
    out: dict[str, Any] = {"box": box}
    t0 = time.perf_counter()
    out["pipeline"] = pipeline_workspace(root, stele, box)
    out["pipeline"]["until_carve_s"] = round(time.perf_counter() - t0, 2)
    gt_v, gt_f, _ = load_ply(stele / "gt" / "mesh.ply")
    volume = root / "carve" / "volume.npz"
    if volume.is_file():
        folder = case_folder(work, "carved", root)
        (folder / "carve").symlink_to(root / "carve")
        try:
            out["carved"] = last_stages(folder, stele, floor_z + 0.01)
        except StageError as e:
            out["carved"] = {"error": str(e)}
        print(json.dumps({"carved": out["carved"].get("geometry", out["carved"])}, default=str)[:2000])
    for name, like, res in (("gt_volume", volume if volume.is_file() else None, 200), ("gt_volume_dense", None, 360)):
        folder = case_folder(work, name, root)
        gt_volume(folder, (gt_v, gt_f), like, box, res)
        out[name] = last_stages(folder, stele, floor_z + 0.01, exposure_off=name == "gt_volume")
        print(json.dumps({name: out[name]["geometry"]}, default=str)[:2000])
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("bench/mesh.json"))
    parser.add_argument("--datasets", type=Path, default=default_datasets())
    parser.add_argument("--work", type=Path, default=None, help="keep the workspaces here (default: a temp dir)")
    args = parser.parse_args()
    results: dict[str, Any] = {"surface_nets_sphere": sphere_case()}
    print(json.dumps(results["surface_nets_sphere"]))
    stele = args.datasets / "synthetic_stele"
    work = args.work or Path(tempfile.mkdtemp(prefix="apadana-bench-mesh-"))
    try:
        if (stele / "video.mp4").is_file():
            results["synthetic_stele"] = stele_cases(stele, work)
        else:
            results["synthetic_stele"] = {"skipped": f"{stele} not found"}
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    results["bars"] = bars(results["surface_nets_sphere"], results["synthetic_stele"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "note": "shared machine: timings pessimistic",
        },
        "results": results,
    }
    args.out.write_text(json.dumps(payload, indent=2, default=str) + "\n")
    print(json.dumps(results["bars"], indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
