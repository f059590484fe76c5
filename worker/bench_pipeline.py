"""The whole pipeline on the synthetic stele, end to end with our own cameras (issue 4's last bar):

    python -m worker.bench_pipeline --out bench/pipeline.json [--datasets ../shared/datasets] [--work DIR]

Runs every stage of the registry on ``synthetic_stele/video.mp4`` with the default options (our
calibration, the carving box from the sparse points), the same calls as ``apadana run``, timing
each stage. Our world frame is arbitrary (up to a similarity), so the mesh is brought into the
true frame by the similarity that maps our camera centres onto the true ones (Umeyama), then
measured against ``gt/mesh.ply`` like the mesh benchmark: accuracy (90th percentile, estimate →
truth) as % of the box diagonal, completeness and F-score at 2 %, and the vertex colour error
against ``gt/mesh_shaded.ply`` after one global per-channel gain.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from worker.bench import default_datasets
from worker.pipeline.colmap_io import read_model
from worker.pipeline.configs import JobOptions
from worker.pipeline.evaluate import similarity_umeyama
from worker.pipeline.inputs import import_source
from worker.pipeline.mesh_quality import colour_error, compare_meshes, load_ply
from worker.pipeline.registry import STAGE_NAMES
from worker.pipeline.runner import StageError, run_stage
from worker.pipeline.workspace import Workspace, read_json


def run_all(root: Path, video: Path) -> dict[str, Any]:
    """Every stage on ``video`` in workspace ``root``: per-stage wall time, total, or the error."""
    ws = Workspace(root)
    if not ws.input_dir.exists():
        import_source(video, ws.input_dir)
    out: dict[str, Any] = {"stage_wall_s": {}}
    t0 = time.perf_counter()
    for name in STAGE_NAMES:
        try:
            report = run_stage(root, name, JobOptions()).report
        except StageError as e:
            out["error"] = f"{name}: {e}"
            break
        out["stage_wall_s"][name] = report.get("wall_time_s")
    out["total_wall_s"] = round(time.perf_counter() - t0, 2)
    return out


def measure(root: Path, stele: Path) -> dict[str, Any]:
    """Align our frame to the truth by the camera centres and measure the mesh and its colours."""
    ours = read_model(root / "calibration")
    truth = read_model(stele / "gt")
    ours_c = {im.name: im.center for im in ours.images.values()}
    true_c = {im.name: im.center for im in truth.images.values()}
    names = sorted(ours_c.keys() & true_c.keys())
    src = np.array([ours_c[n] for n in names])
    dst = np.array([true_c[n] for n in names])
    sim = similarity_umeyama(src, dst)
    with np.load(root / "surface" / "surface.npz") as z:
        vertices, faces = sim.apply(z["vertices"]), z["faces"]
    with np.load(root / "colour" / "colour.npz") as z:
        colors, seen = z["colors"], z["seen"]
    gt_v, gt_f, _ = load_ply(stele / "gt" / "mesh.ply")
    vis_v, vis_f, _ = load_ply(stele / "gt" / "mesh_visible.ply")
    shaded_v, shaded_f, shaded_c = load_ply(stele / "gt" / "mesh_shaded.ply")
    assert shaded_c is not None
    bbox = read_json(stele / "gt" / "bbox.json")
    geometry = compare_meshes(
        vertices,
        faces,
        gt_v,
        gt_f,
        np.array(bbox["min"]),
        np.array(bbox["max"]),
        completeness_mesh=(vis_v, vis_f),
        min_z=0.014,
    )
    err = colour_error(vertices, colors, shaded_v, shaded_c, shaded_f, 0.02 * bbox["diagonal"], seen > 0)
    residual = np.linalg.norm(sim.apply(src) - dst, axis=1)
    return {
        "registered_frames": len(names),
        "alignment_residual_m": {"median": float(np.median(residual)), "max": float(residual.max())},
        "geometry": geometry,
        "colour_error": err,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("bench/pipeline.json"))
    parser.add_argument("--datasets", type=Path, default=default_datasets())
    parser.add_argument("--work", type=Path, default=None, help="keep the workspace here (default: a temp dir)")
    args = parser.parse_args()
    stele = args.datasets / "synthetic_stele"
    if not (stele / "video.mp4").is_file():
        print(f"skipped: {stele} is absent")
        return 0
    work = args.work or Path(tempfile.mkdtemp(prefix="apadana-pipeline-"))
    result: dict[str, Any] = {"benchmark": "pipeline", "input": str(stele / "video.mp4"), "cpus": os.cpu_count()}
    result |= run_all(work / "stele", stele / "video.mp4")
    if "error" not in result:
        result |= measure(work / "stele", stele)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=float) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "geometry"}, indent=2, default=float))
    if "geometry" in result:
        print(json.dumps(result["geometry"], default=float)[:1500])
    return 0 if "error" not in result else 1


if __name__ == "__main__":
    raise SystemExit(main())
