"""The carve benchmark's speed case, carried to a GPU machine (issue 4: "when a GPU machine is
available, run the same carve benchmark there once, in one prepared script").

A GPU machine here has no network, no data sets and of the project's packages only NumPy, SciPy
and OpenCV, so the case travels as one file and replays with those and moderngl:

    # here (the full install and ../shared/datasets): record the case, carved on this machine's GL
    python -m worker.bench_carve_gpu export --out .device/carve_case.npz
    # there (numpy + moderngl + glcontext; tools/device_carve/run.sh sets them up)
    python -m worker.bench_carve_gpu run --case .device/carve_case.npz --out $OUT/carve_gpu.json

``export`` runs the carve stage function (:func:`worker.pipeline.carve.run`, what the worker
runs) on :mod:`worker.bench_carve`'s speed case — the dinoRing 200 × 176 × 138 voxel box, 12
views, true cameras — once with the silhouette pre-carve and once without, and records what the
stage handed its kernel backend: the grid, the views, their images, the kernel parameters, the
silhouette views and masks, the sweep settings; and what came out: the occupancy and the times.
``run`` replays exactly those inputs through the same calls the stage makes
(:class:`~worker.pipeline.carving.gl.GLCarver`, ``silhouette_carve``,
:func:`~worker.pipeline.carving.sweep.run_sweeps`), times them, and counts the voxels that differ
from the recording (the shaders' arithmetic is ``precise``, so a conforming driver should carve
the same voxels).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import platform
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.carving.sweep import KernelParams, run_sweeps
from worker.pipeline.carving.views import CarveView
from worker.pipeline.carving.volume import Grid

CASES = ("silhouette on", "silhouette off")
"""The recorded runs of the speed case (the option ``silhouette`` of each)."""


@dataclasses.dataclass
class Recording:
    """What one carve stage run handed its backend, and what it got back."""

    grid: Grid
    views: list[CarveView]
    images: list[NDArray[np.uint8]]
    params: KernelParams
    sweep_args: dict[str, Any]
    """``run_sweeps``'s arguments but the backend and the progress callback."""
    hull_views: list[CarveView] = dataclasses.field(default_factory=list)
    hull_masks: NDArray[np.uint8] | None = None
    """(S, H, W) uint8 silhouette masks of ``hull_views`` (None: no pre-carve)."""
    occupancy: NDArray[np.uint8] | None = None
    """(X, Y, Z) uint8 the carve's result."""
    device: str = ""
    time_s: dict[str, float] = dataclasses.field(default_factory=dict)


class _RecordingBackend:
    """A backend that passes every call to the real one and notes the silhouette inputs."""

    def __init__(self, backend: Any, rec: dict[str, Any]) -> None:
        self._backend, self._rec = backend, rec

    def silhouette_carve(self, views: Sequence[CarveView], masks: NDArray[np.uint8]) -> int:
        self._rec["hull_views"], self._rec["hull_masks"] = list(views), np.asarray(masks, np.uint8)
        return int(self._backend.silhouette_carve(views, masks))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._backend, name)


@contextmanager
def recording(rec: dict[str, Any]) -> Iterator[None]:
    """While active, :func:`worker.pipeline.carve.run` records its backend's inputs and result
    into ``rec`` (the stage itself runs unchanged)."""
    from worker.pipeline import carve

    make_backend, sweeps = carve.make_backend, carve.run_sweeps

    def make(cfg: Any, grid: Grid, views: Any, images: Any, params: KernelParams) -> tuple[Any, str]:
        backend, device = make_backend(cfg, grid, views, images, params)
        rec.update(grid=grid, views=list(views), images=[np.asarray(i) for i in images], params=params)
        return _RecordingBackend(backend, rec), device

    def sweep(backend: Any, *args: Any, **kwargs: Any) -> Any:
        bound = inspect.signature(sweeps).bind(backend, *args, **kwargs)
        rec["sweep_args"] = {k: v for k, v in bound.arguments.items() if k not in ("backend", "progress")}
        log = sweeps(backend, *args, **kwargs)
        rec["occupancy"] = backend.occupancy()
        return log

    with mock.patch.object(carve, "make_backend", make), mock.patch.object(carve, "run_sweeps", sweep):
        yield


def record_case(root: Path, silhouette: str) -> Recording:
    """Run the carve stage on the speed case's workspace ``root`` (frames and true cameras) with
    the pre-carve option ``silhouette``; return the recording."""
    from worker.bench_carve import RINGS, fitted_box
    from worker.pipeline import carve
    from worker.pipeline.configs.carve import CarveConfig

    _folder, _par, box = RINGS["dinoRing"]
    lo, hi = fitted_box(box, (200, 176, 138), 0.05)
    cfg = CarveConfig.model_validate({"box_min": lo, "box_max": hi, "views": 12, "silhouette": silhouette})
    rec: dict[str, Any] = {}
    with recording(rec):
        report = carve.run(root, root / ".staging" / "carve-gpu-export", cfg, lambda f, m: None)
    return Recording(**rec, device=report["device"], time_s=report["time_s"])


# -- the case file ------------------------------------------------------------------------


def _views_arrays(prefix: str, views: Sequence[CarveView]) -> dict[str, NDArray[Any]]:
    return {
        f"{prefix}_index": np.array([v.index for v in views], np.int64),
        f"{prefix}_name": np.array([v.name for v in views]),
        f"{prefix}_R": np.array([v.R for v in views], np.float64).reshape(-1, 3, 3),
        f"{prefix}_t": np.array([v.t for v in views], np.float64).reshape(-1, 3),
        f"{prefix}_params": np.array([v.params for v in views], np.float64).reshape(-1, 5),
        f"{prefix}_size": np.array([(v.width, v.height) for v in views], np.int64).reshape(-1, 2),
        f"{prefix}_gain": np.array([v.gain for v in views], np.float64).reshape(-1, 3),
    }


def _views_from(z: Any, prefix: str) -> list[CarveView]:
    names = z[f"{prefix}_name"]
    return [
        CarveView(
            index=int(z[f"{prefix}_index"][i]),
            name=str(names[i]),
            R=z[f"{prefix}_R"][i],
            t=z[f"{prefix}_t"][i],
            params=z[f"{prefix}_params"][i],
            width=int(z[f"{prefix}_size"][i, 0]),
            height=int(z[f"{prefix}_size"][i, 1]),
            gain=z[f"{prefix}_gain"][i],
        )
        for i in range(len(names))
    ]


def save_recordings(path: Path, recordings: dict[str, Recording]) -> None:
    """Write the recordings into one compressed ``.npz`` (case ``c`` under the prefix ``c<i>_``)."""
    arrays: dict[str, NDArray[Any]] = {}
    meta: dict[str, Any] = {"cases": []}
    for i, (label, r) in enumerate(recordings.items()):
        p = f"c{i}"
        meta["cases"].append(
            {
                "label": label,
                "grid": {
                    "box_min": r.grid.box_min.tolist(),
                    "voxel_size": r.grid.voxel_size,
                    "dims": list(r.grid.dims),
                },
                "params": dataclasses.asdict(r.params),
                "sweep_args": r.sweep_args,
                "hull": r.hull_masks is not None,
                "device": r.device,
                "time_s": r.time_s,
            }
        )
        arrays |= _views_arrays(f"{p}_views", r.views) | {f"{p}_images": np.stack(r.images)}
        if r.hull_masks is not None:
            arrays |= _views_arrays(f"{p}_hull", r.hull_views) | {f"{p}_masks": r.hull_masks}
        if r.occupancy is not None:
            arrays[f"{p}_occupancy"] = np.packbits(r.occupancy.astype(bool).reshape(-1))
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]


def load_recordings(path: Path) -> dict[str, Recording]:
    """Inverse of :func:`save_recordings`."""
    out: dict[str, Recording] = {}
    with np.load(path) as z:
        meta = json.loads(str(z["meta"]))
        for i, case in enumerate(meta["cases"]):
            p, g = f"c{i}", case["grid"]
            grid = Grid(np.array(g["box_min"], np.float64), float(g["voxel_size"]), tuple(g["dims"]))
            occ = None
            if f"{p}_occupancy" in z.files:
                bits = np.unpackbits(z[f"{p}_occupancy"])[: grid.count]
                occ = bits.reshape(grid.dims).astype(np.uint8)
            out[case["label"]] = Recording(
                grid=grid,
                views=_views_from(z, f"{p}_views"),
                images=list(z[f"{p}_images"]),
                params=KernelParams(**case["params"]),
                sweep_args=case["sweep_args"],
                hull_views=_views_from(z, f"{p}_hull") if case["hull"] else [],
                hull_masks=z[f"{p}_masks"] if case["hull"] else None,
                occupancy=occ,
                device=case["device"],
                time_s=case["time_s"],
            )
    return out


# -- the replay ---------------------------------------------------------------------------


def replay(r: Recording, clock: Callable[[], float] = time.perf_counter) -> dict[str, Any]:
    """Carve ``r``'s inputs on this machine's GL with the stage's calls; times and voxels."""
    from worker.pipeline.carving.gl import GLCarver, renderer, shared_context

    t0 = clock()
    ctx = shared_context()
    backend = GLCarver(r.grid, r.views, r.images, r.params, ctx=ctx)
    t1 = clock()
    if r.hull_masks is not None:
        backend.silhouette_carve(r.hull_views, r.hull_masks)
    t2 = clock()
    log = run_sweeps(backend, **r.sweep_args)
    occupancy = backend.occupancy()
    t3 = clock()
    backend.release()
    out: dict[str, Any] = {
        "device": renderer(ctx),
        "grid": list(r.grid.dims),
        "views": len(r.views),
        "silhouette": r.hull_masks is not None,
        "sweeps": len(log.sweeps),
        "time_s": {"gpu_setup": round(t1 - t0, 4), "silhouette": round(t2 - t1, 4), "sweeps": round(t3 - t2, 4)},
        "solid_voxels": int(occupancy.sum()),
    }
    out["time_s"]["total"] = round(t3 - t0, 4)
    if r.occupancy is not None:
        out["recorded"] = {"device": r.device, "time_s": r.time_s, "solid_voxels": int(r.occupancy.sum())}
        out["voxels_differing_from_recording"] = int(np.count_nonzero(occupancy != r.occupancy))
    return out


def export(out: Path, datasets: Path) -> int:
    """Record both cases (``CASES``) into ``out``."""
    import shutil
    import tempfile

    from worker.bench_carve import RINGS, gt_workspace

    folder, par, _box = RINGS["dinoRing"]
    if not (datasets / par).is_file():
        print(f"{datasets / par} not found: nothing to export")
        return 1
    root = Path(tempfile.mkdtemp(prefix="apadana-carve-gpu-"))
    try:
        gt_workspace(root, datasets / folder, datasets / par)
        recordings = {label: record_case(root, label.split()[-1]) for label in CASES}
    finally:
        shutil.rmtree(root, ignore_errors=True)
    save_recordings(out, recordings)
    for label, r in recordings.items():
        print(label, r.device, r.time_s, "solid", int(r.occupancy.sum()) if r.occupancy is not None else None)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0


def run(case: Path, out: Path, repeats: int) -> int:
    """Replay every recorded case ``repeats`` times; write the results as JSON to ``out``."""
    results = []
    for label, r in load_recordings(case).items():
        runs = [replay(r) for _ in range(repeats)]
        best = min(runs, key=lambda x: x["time_s"]["total"])
        results.append(
            {
                "case": f"dinoRing 200x176x138, 12 views, {label}",
                **best,
                "runs_total_s": [x["time_s"]["total"] for x in runs],
            }
        )
        print(json.dumps(results[-1]))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps({"machine": platform.node(), "python": platform.python_version(), "results": results}, indent=1)
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    ex = sub.add_parser("export", help="record the speed case here")
    ex.add_argument("--out", type=Path, default=Path(".device/carve_case.npz"))
    ex.add_argument("--datasets", type=Path, default=None, help="default: $APADANA_DATASETS or ../shared/datasets")
    rp = sub.add_parser("run", help="replay a recorded case on this machine's GL")
    rp.add_argument("--case", type=Path, default=Path(".device/carve_case.npz"))
    rp.add_argument("--out", type=Path, default=Path("bench/carve_gpu.json"))
    rp.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    if args.command == "export":
        from worker.bench import default_datasets

        return export(args.out, args.datasets or default_datasets())
    return run(args.case, args.out, args.repeats)


if __name__ == "__main__":
    raise SystemExit(main())
