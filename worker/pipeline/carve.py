"""The ``carve`` stage: the volume occupied by the object, by GPU voxel carving with a colour-
consistency test — Sainz, Bagherzadeh & Susin, "Hardware accelerated voxel carving" (SIACG
2002) as used in Sainz et al., "Persepolis" (EG 2003, §2.2), after space carving (Kutulakos &
Seitz, IJCV 2000) and voxel colouring (Seitz & Dyer, IJCV 1999).

Steps:

1. **Volume** (:mod:`~worker.pipeline.carving.volume`): the box from the options
   (``box_min``/``box_max``, world coordinates), else from the sparse points of the calibration
   (robust percentiles plus a margin), else the region all cameras look at; ``resolution`` cubic
   voxels along its longest axis. With ``ground: auto`` a box from the points stands on the
   ground plane found among them (:mod:`~worker.pipeline.carving.ground`): its axes follow the
   ground and the object, its floor is ``ground_clearance`` voxels above the ground.
2. **Views** (:mod:`~worker.pipeline.carving.views`): ``views`` posed frames spread evenly over
   the camera path, with their exposure gains (``exposure/gains.json``; all 1 without it), which
   multiply the colours before every histogram.
3. **Silhouette pre-carve** (optional, :mod:`~worker.pipeline.carving.silhouette`): on a dark
   background, the visual hull of up to ``silhouette_frames`` object masks.
4. **Progressive plane sweeps** (:mod:`~worker.pipeline.carving.sweep`) of the colour-consistency
   test on the GPU (:mod:`~worker.pipeline.carving.gl`), repeated until a sweep carves nothing.

Inputs: ``frames/`` (index.json + PNGs), ``calibration/`` (COLMAP text model, image names =
frame names), optional ``exposure/gains.json``
(``{"reference": i, "frames": [{"index", "name", "gain": [b, g, r]}]}``, BGR like the frames).

Output ``carve/volume.npz`` (``numpy.load``):

==================== ================= ======================================================
``occupancy``        (X, Y, Z) uint8   1 = solid
``world_from_voxel`` (4, 4) float64    voxel index (i, j, k, 1) of a voxel's centre → world
``voxel_size``       () float64        side of a voxel, world units
``box_min``          (3,) float64      lower corner of the voxel grid (box frame)
``box_max``          (3,) float64      upper corner, ``box_min + (X, Y, Z) · voxel_size``
``box_from_world``   (3, 3) float64    rotation world → box frame (identity: world axes)
``floor_on_ground``  () bool           the box's floor is a cut just above the ground plane
``views``            (V,) int64        frame indices of the colour-test views
==================== ================= ======================================================
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from worker.pipeline.carving.ground import GroundPlane, box_from_ground, find_ground
from worker.pipeline.carving.silhouette import background_is_dark, object_mask
from worker.pipeline.carving.sweep import AXES, CarveBackend, KernelParams, choose_axis, run_sweeps
from worker.pipeline.carving.threshold import offset_contrast
from worker.pipeline.carving.views import CarveView, evenly_spaced, select_views
from worker.pipeline.carving.volume import (
    Grid,
    box_from_points,
    box_from_views,
    closest_point_to_axes,
    grid_for_box,
    object_points,
)
from worker.pipeline.colmap_io import Model
from worker.pipeline.configs.carve import CarveConfig
from worker.pipeline.runner import StageError
from worker.pipeline.stage_io import read_calibration, read_frames
from worker.pipeline.workspace import read_json

DARK_CHECK_FRAMES = 8
"""Frames examined to decide ``silhouette: auto``."""


def colour_threshold(
    cfg: CarveConfig, hull: bool, images: Sequence[NDArray[np.uint8]], views: Sequence[CarveView], grid: Grid
) -> float:
    """The mean-colour threshold (0–255 levels): ``cfg.colour_threshold``, or when it is ``None``
    the automatic one: ``colour_threshold_hull`` with a silhouette pre-carve (``hull``), else
    the larger of ``colour_threshold_min`` and ``colour_contrast_factor`` × the texture measure
    of the colour-test ``images`` of ``views``."""
    if cfg.colour_threshold is not None:
        return cfg.colour_threshold
    if hull:
        return cfg.colour_threshold_hull
    texture = cfg.colour_contrast_factor * offset_contrast(images, views, grid)
    return min(255.0, round(max(cfg.colour_threshold_min, texture), 2))


def kernel_params(cfg: CarveConfig, hull: bool = True, threshold: float = 255.0) -> KernelParams:
    """The kernels' numbers from the stage options, for a run with (``hull``) or without a
    silhouette pre-carve (without one, both consistency fractions are at least
    ``cfg.free_fraction``), and the mean-colour ``threshold`` (0–255 levels)."""
    floor = 0.0 if hull else cfg.free_fraction
    return KernelParams(
        bins=cfg.histogram_bins,
        correlation_threshold=cfg.correlation_threshold,
        partner_fraction=max(cfg.partner_fraction, floor),
        min_consistent_fraction=max(cfg.min_consistent_fraction, floor),
        min_views=cfg.min_views,
        min_footprint_pixels=cfg.min_footprint_pixels,
        footprint_scale=cfg.footprint_scale,
        depth_tolerance=cfg.depth_tolerance,
        splat_scale=cfg.splat_scale,
        colour_threshold=threshold,
        colour_knee=cfg.colour_threshold_knee,
        colour_floor=cfg.colour_threshold_floor,
        saturation_level=cfg.saturation_level,
        skip_unchanged=cfg.skip_unchanged,
        slice_passes=cfg.slice_passes,
    )


# --------------------------------------------------------------------------------------------
# inputs


def read_gains(root: Path, n_frames: int) -> tuple[NDArray[np.float64], bool]:
    """(F, 3) BGR gain per frame index from ``exposure/gains.json`` (ones without it) and whether
    the file was there."""
    gains = np.ones((n_frames, 3))
    path = root / "exposure" / "gains.json"
    if not path.is_file():
        return gains, False
    try:
        for entry in read_json(path)["frames"]:
            g = np.asarray(entry["gain"], dtype=np.float64)
            if g.shape != (3,) or not np.all(np.isfinite(g)) or np.any(g <= 0):
                raise ValueError(f"bad gain {entry['gain']!r} for frame {entry.get('index')}")
            gains[int(entry["index"])] = g
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise StageError(f"cannot read {path}: {exc}") from exc
    return gains, True


def posed_views(index: dict[str, Any], model: Model, gains: NDArray[np.float64]) -> list[CarveView]:
    """A :class:`CarveView` for every frame that has a pose in ``model`` (matched by name)."""
    by_name = {im.name: im for im in model.images.values()}
    views = []
    for f in index["frames"]:
        im = by_name.get(f["name"])
        if im is None:
            continue
        cam = model.cameras[im.camera_id]
        views.append(
            CarveView(int(f["index"]), f["name"], im.R, im.t, cam.params, cam.width, cam.height, gains[int(f["index"])])
        )
    return views


def load_images(root: Path, index: dict[str, Any], views: Sequence[CarveView]) -> list[NDArray[np.uint8]]:
    """The BGR frames of ``views``; ``StageError`` on a missing file or a size that disagrees
    with the camera."""
    files = {int(f["index"]): f["file"] for f in index["frames"]}
    images = []
    for v in views:
        path = root / "frames" / files[v.index]
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise StageError(f"cannot read frame {path}")
        if image.shape[:2] != (v.height, v.width):
            raise StageError(
                f"frame {v.name} is {image.shape[1]}×{image.shape[0]} but its camera is {v.width}×{v.height}"
            )
        images.append(np.asarray(image, dtype=np.uint8))
    return images


@dataclass(frozen=True)
class BoxFrame:
    """Where the carving grid lies: ``grid`` in the box frame, ``box_from_world`` (3, 3) the
    rotation into it (identity for an axis-aligned box), where the box came from, and the ground
    found under the object (``None``: none used)."""

    grid: Grid
    box_from_world: NDArray[np.float64]
    source: str
    ground: GroundPlane | None = None

    def world_from_voxel(self) -> NDArray[np.float64]:
        """(4, 4) float64: voxel index (i, j, k, 1) of a voxel's centre → world (x, y, z, 1)."""
        world_from_box = np.eye(4)
        world_from_box[:3, :3] = self.box_from_world.T
        return world_from_box @ self.grid.world_from_voxel()

    def views(self, views: Sequence[CarveView]) -> list[CarveView]:
        """``views`` with their poses as cam_from_box (``R · box_from_worldᵀ``; no translation)."""
        return [replace(v, R=v.R @ self.box_from_world.T) for v in views]


def carving_grid(cfg: CarveConfig, model: Model, views: Sequence[CarveView]) -> BoxFrame:
    """The voxel grid: from the options (world axes), else from the sparse points (on the ground
    when ``cfg.ground`` finds it, :mod:`~worker.pipeline.carving.ground`), else the region all
    cameras look at."""
    eye = np.eye(3)
    if cfg.box_min is not None and cfg.box_max is not None:
        return BoxFrame(grid_for_box(cfg.box_min, cfg.box_max, cfg.resolution), eye, "options")
    points = np.array([p.xyz for p in model.points.values()]).reshape(-1, 3)
    centres, axes = [v.centre for v in views], [v.axis for v in views]
    if len(points) >= 4:
        try:
            near = points
            if cfg.box_object_fraction is not None and len(views) >= 2:
                near = object_points(points, centres, axes, cfg.box_object_fraction)
            if cfg.ground == "auto" and len(views) >= 3:
                try:
                    frame = grid_on_ground(cfg, points, near, views)
                except ValueError:  # a degenerate box on the ground: the box along the world axes
                    frame = None
                if frame is not None:
                    return frame
            lo, hi = box_from_points(near, cfg.box_percentile, cfg.box_margin)
            return BoxFrame(grid_for_box(lo, hi, cfg.resolution), eye, "points")
        except ValueError:
            pass
    try:
        lo, hi = box_from_views(centres, axes, [v.half_fov for v in views])
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise StageError(f"no box: give carve.box_min/box_max (no usable sparse points, and {exc})") from exc
    return BoxFrame(grid_for_box(lo, hi, cfg.resolution), eye, "views")


def grid_on_ground(
    cfg: CarveConfig,
    points: NDArray[np.float64],
    near: NDArray[np.float64],
    views: Sequence[CarveView],
) -> BoxFrame | None:
    """The box standing on the ground plane of the sparse ``points`` (N, 3), over the object points
    ``near`` (K, 3) above it, its floor ``cfg.ground_clearance`` voxels over the ground; ``None``
    when no ground plane is found or no object points stand above it (``ValueError`` for a
    degenerate box)."""
    centres = np.array([v.centre for v in views])
    target = closest_point_to_axes(centres, [v.axis for v in views])
    scale = float(np.median(np.linalg.norm(centres - target, axis=1)))
    tolerance = cfg.ground_tolerance * scale
    ground = find_ground(points, centres, [-v.R[1] for v in views], target, tolerance)
    if ground is None:
        return None
    above = near[ground.height(near) > 2.0 * tolerance]
    if len(above) < 4:
        return None
    rotation = box_from_ground(ground, above)
    boxed = above @ rotation.T
    lo, hi = box_from_points(boxed, cfg.ground_box_percentile, cfg.box_margin)  # across: past the clutter
    hi[2] = box_from_points(boxed, cfg.box_percentile, cfg.box_margin)[1][2]  # up: to the object's top
    lo[2] = ground.offset  # the object stands on the ground: the box reaches down to it …
    size = float(np.max(hi - lo)) / cfg.resolution
    # … and its floor stays clear of the ground (the colour test cannot carve what rests on it)
    lo[2] = ground.offset + cfg.ground_clearance * size
    grid = grid_for_box(lo, hi, cfg.resolution)
    # grid_for_box centres the grid on the box; keep the floor where it was put (the top moves up)
    floored = Grid(
        box_min=np.array([grid.box_min[0], grid.box_min[1], lo[2]]), voxel_size=grid.voxel_size, dims=grid.dims
    )
    return BoxFrame(floored, rotation, "points on the ground", ground)


# --------------------------------------------------------------------------------------------
# silhouettes


def voxel_radius_px(view: CarveView, grid: Grid) -> float:
    """Largest projected radius (pixels) of a voxel's circumscribed sphere in ``view`` over the box."""
    z = (grid.corners() @ view.R.T + view.t)[:, 2]
    zmin = max(float(z.min()), 0.5 * grid.voxel_size)
    return float(0.5 * np.sqrt(3.0) * grid.voxel_size * view.params[0] / zmin)


def silhouette_masks(
    root: Path, index: dict[str, Any], views: Sequence[CarveView], grid: Grid, cfg: CarveConfig
) -> NDArray[np.uint8]:
    """(S, H, W) uint8 conservative object masks (1 = object) of ``views``: the object mask dilated
    by ``silhouette_dilate_px`` plus ``silhouette_voxel_margin`` × the voxels' projected radius."""
    masks = []
    for v, image in zip(views, load_images(root, index, views), strict=True):
        grow = cfg.silhouette_dilate_px + int(np.ceil(cfg.silhouette_voxel_margin * voxel_radius_px(v, grid)))
        masks.append(object_mask(image, cfg.silhouette_threshold, cfg.silhouette_close_px, grow))
    return np.stack(masks).astype(np.uint8)


def silhouette_decision(
    root: Path, index: dict[str, Any], views: Sequence[CarveView], cfg: CarveConfig
) -> tuple[bool, dict[str, Any]]:
    """Whether to pre-carve, and why."""
    if cfg.silhouette == "off":
        return False, {"mode": "off"}
    sample = [views[i] for i in evenly_spaced(len(views), DARK_CHECK_FRAMES)]
    dark, figures = background_is_dark(load_images(root, index, sample), cfg.silhouette_threshold)
    return (cfg.silhouette == "on" or dark), {"mode": cfg.silhouette, "dark_background": dark, **figures}


# --------------------------------------------------------------------------------------------
# the stage


def make_backend(
    cfg: CarveConfig,
    grid: Grid,
    views: Sequence[CarveView],
    images: Sequence[NDArray[np.uint8]],
    params: KernelParams,
) -> tuple[CarveBackend, str]:
    """The kernel backend named by ``cfg.backend`` with the kernels' ``params``, and a line
    describing it."""
    if cfg.backend == "numpy":
        from worker.pipeline.carving.kernels_numpy import NumpyCarver

        return NumpyCarver(grid, views, images, params), "numpy reference"
    try:
        from worker.pipeline.carving.gl import GLCarver, renderer

        carver = GLCarver(grid, views, images, params)
    except RuntimeError as exc:
        raise StageError(f"{exc} (set carve.backend to 'numpy' to carve on the CPU, slowly)") from exc
    return carver, renderer(carver.ctx)


def run(root: Path, out: Path, cfg: CarveConfig, progress: Callable[[float, str], None]) -> dict[str, Any]:
    """Carve the object's volume; writes ``out/carve/volume.npz``; returns the report figures."""
    t_start = time.perf_counter()
    index = read_frames(root)
    model = read_calibration(root)
    gains, have_gains = read_gains(root, len(index["frames"]))
    posed = posed_views(index, model, gains)
    if len(posed) < 2:
        raise StageError(f"{len(posed)} frames have a pose in calibration/: need at least 2 to carve")
    frame = carving_grid(cfg, model, posed)
    grid = frame.grid
    posed = frame.views(posed)
    ordered = index.get("source") == "video"
    sharpness = [float(f.get("blur") or 0.0) for f in index["frames"]]
    chosen = select_views([v.centre for v in posed], cfg.views, ordered, [sharpness[v.index] for v in posed])
    views = [posed[i] for i in chosen]
    if len(views) < cfg.min_views:
        raise StageError(f"{len(views)} views for the colour test, fewer than min_views = {cfg.min_views}")
    images = load_images(root, index, views)
    progress(0.05, f"{len(views)} views, grid {grid.dims}")

    use_hull, hull_report = silhouette_decision(root, index, posed, cfg)
    t_setup = time.perf_counter()
    params = kernel_params(cfg, use_hull, colour_threshold(cfg, use_hull, images, views, grid))
    backend, device = make_backend(cfg, grid, views, images, params)
    hull_carved = 0
    t_hull = time.perf_counter()
    if use_hull:
        hull_views = [posed[i] for i in evenly_spaced(len(posed), cfg.silhouette_frames)]
        masks = silhouette_masks(root, index, hull_views, grid, cfg)
        hull_carved = backend.silhouette_carve(hull_views, masks)
        hull_report["frames"] = len(hull_views)
    hull_report |= {"used": use_hull, "carved": hull_carved, "time_s": round(time.perf_counter() - t_hull, 4)}
    after_hull = grid.count - hull_carved
    progress(0.1, f"silhouette pre-carve: {after_hull} voxels left" if use_hull else "no silhouette pre-carve")

    axis = choose_axis(grid, views) if cfg.sweep_axis == "auto" else AXES.index(cfg.sweep_axis)

    def on_sweep(n: int, carved: int) -> None:
        progress(min(0.95, 0.1 + 0.85 * n / cfg.max_sweeps), f"sweep {n}: {carved} voxels carved")

    t_carve = time.perf_counter()
    log = run_sweeps(backend, axis, cfg.max_sweeps, cfg.alternate, on_sweep, cfg.min_carved_fraction)
    t_done = time.perf_counter()
    occupancy = backend.occupancy()

    dest = out / "carve"
    dest.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        dest / "volume.npz",
        occupancy=occupancy,
        world_from_voxel=frame.world_from_voxel(),
        box_from_world=frame.box_from_world,
        floor_on_ground=np.bool_(frame.ground is not None),
        silhouette_carved=np.bool_(use_hull),
        voxel_size=np.float64(grid.voxel_size),
        box_min=grid.box_min,
        box_max=grid.box_max,
        views=np.array([v.index for v in views], dtype=np.int64),
    )
    solid = int(occupancy.sum())
    world_corners = grid.corners() @ frame.box_from_world  # (8, 3): the box's corners, world
    return {
        "device": device,
        "backend": cfg.backend,
        "grid": list(grid.dims),
        "voxels": grid.count,
        "voxel_size": grid.voxel_size,
        "box_min": grid.box_min.tolist(),
        "box_max": grid.box_max.tolist(),
        "box_source": frame.source,
        "box_from_world": frame.box_from_world.round(8).tolist(),
        "box_frame": "box_min/box_max are in the box frame (box = box_from_world · world); "
        "world_box_min/world_box_max bound the box in world coordinates, as carve.box_min/box_max take them",
        "world_box_min": world_corners.min(axis=0).tolist(),
        "world_box_max": world_corners.max(axis=0).tolist(),
        "ground": frame.ground.report() if frame.ground is not None else None,
        "views": [v.name for v in views],
        "view_indices": [v.index for v in views],
        "exposure_gains": have_gains,
        "colour_threshold": params.colour_threshold,
        "colour_threshold_knee": params.colour_knee,
        "colour_threshold_floor": params.colour_floor,
        "saturation_level": params.saturation_level,
        "partner_fraction": params.partner_fraction,
        "min_consistent_fraction": params.min_consistent_fraction,
        "silhouette": hull_report,
        "voxels_after_silhouette": after_hull,
        **log.report(),
        "solid_voxels": solid,
        "occupancy_fraction": round(solid / grid.count, 6),
        "time_s": {
            "setup": round(t_setup - t_start, 4),
            "gpu_setup": round(t_hull - t_setup, 4),
            "silhouette": hull_report["time_s"],
            "sweeps": round(t_done - t_carve, 4),
            "total": round(time.perf_counter() - t_start, 4),
        },
    }
