"""``make bench``: ingest + track on the shared data sets, timed, with the track quality against
the ground-truth cameras; writes one JSON file.

    python -m worker.bench --out bench/track.json [--datasets ../shared/datasets]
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

from worker.pipeline.inputs import import_source
from worker.pipeline.middlebury import read_par
from worker.pipeline.runner import run_stage
from worker.pipeline.track_quality import epipolar_errors, load_tracks, summarise
from worker.pipeline.workspace import Workspace, read_json

# (name, input relative to the datasets folder, par file, camera name of frame k (1-based) or of an image)
CASES: tuple[tuple[str, str, str | None, str | None], ...] = (
    (
        "templeRing video",
        "templeRing/temple_ring.mp4",
        "templeRing/temple_ring_video_par.txt",
        "video_frame_{k:04d}.png",
    ),
    ("dinoRing video", "dinoRing/dino_ring.mp4", "dinoRing/dinoR_par.txt", "dinoR{k:04d}.png"),
    ("templeSparseRing images", "templeSparseRing", "templeSparseRing/templeSR_par.txt", None),
    ("synthetic_stele video", "synthetic_stele/video.mp4", None, None),
)


def bench_case(datasets: Path, name: str, rel: str, par: str | None, pattern: str | None) -> dict[str, Any]:
    src = datasets / rel
    root = Path(tempfile.mkdtemp(prefix="apadana-bench-"))
    try:
        import_source(src, Workspace(root).input_dir)
        t0 = time.perf_counter()
        ingest = run_stage(root, "ingest").report
        t1 = time.perf_counter()
        track = run_stage(root, "track").report
        t2 = time.perf_counter()
        result: dict[str, Any] = {
            "case": name,
            "frames": ingest["kept"],
            "ingest_s": round(t1 - t0, 3),
            "track_s": round(t2 - t1, 3),
            "track_fps": round(ingest["kept"] / (t2 - t1), 2),
            "method": track["method"],
            "tracks": track["tracks"],
            "mean_tracks_per_frame": track["mean_tracks_per_frame"],
        }
        if par is not None:
            cams = read_par(datasets / par)
            frames = read_json(root / "frames" / "index.json")["frames"]
            names = [pattern.format(k=f["frame_number"]) if pattern else f["name"] for f in frames]
            errors = epipolar_errors(load_tracks(root), [cams[n] for n in names])
            result["epipolar"] = summarise(errors)
        return result
    finally:
        shutil.rmtree(root, ignore_errors=True)


def default_datasets() -> Path:
    """The shared data sets: ``$APADANA_DATASETS``, else ``../shared/datasets`` beside the repository."""
    return Path(os.environ.get("APADANA_DATASETS", Path(__file__).resolve().parents[2] / "shared" / "datasets"))


def write_results(out: Path, results: list[dict[str, Any]], **extra: Any) -> None:
    """Write a benchmark's ``results`` with the machine and the time to ``out`` (JSON)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {**extra, "machine": {"cpus": os.cpu_count(), "platform": platform.platform()}, "when": time.time()}
    out.write_text(json.dumps({**doc, "results": results}, indent=2) + "\n")
    print(f"wrote {out}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("bench/track.json"))
    parser.add_argument("--datasets", type=Path, default=default_datasets())
    args = parser.parse_args()
    results: list[dict[str, Any]] = []
    for name, rel, par, pattern in CASES:
        if not (args.datasets / rel).exists():
            results.append({"case": name, "skipped": f"{args.datasets / rel} not found"})
            continue
        results.append(bench_case(args.datasets, name, rel, par, pattern))
        print(json.dumps(results[-1]))
    write_results(args.out, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
