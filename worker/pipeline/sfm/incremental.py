"""Incremental reconstruction of a set of frames up to scale (one fragment): two-view start on the
best pair, then repeatedly the frame with the most 2D–3D correspondences is resected, new tracks
are triangulated, and a local bundle adjustment (with outlier rejection) follows each addition —
the usual incremental structure from motion (Pollefeys et al., IJCV 2004; Schönberger & Frahm,
CVPR 2016)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.sfm.adjust import adjust, reject_outliers
from worker.pipeline.sfm.reconstruction import Reconstruction
from worker.pipeline.sfm.resection import correspondences, resect
from worker.pipeline.sfm.tracks import TrackTable
from worker.pipeline.sfm.triangulate import triangulate_tracks
from worker.pipeline.sfm.twoview import best_pair, start_from_pair


@dataclass(frozen=True)
class GrowOptions:
    """Thresholds of the incremental reconstruction."""

    ransac_px: float = 2.0
    """Inlier threshold of the essential-matrix and PnP RANSAC (px)."""
    max_error_px: float = 3.0
    """Observations reprojecting farther than this after adjustment are rejected (px)."""
    min_angle_deg: float = 1.0
    """Smallest triangulation angle of a new point (degrees)."""
    min_inliers: int = 12
    """Fewest PnP inliers to register a frame."""
    pair_max_gap: int = 4
    """The start pair is searched among frames at most this far apart in the fragment's order."""
    local_window: int = 5
    """Local adjustment after each new frame: the last this many registered frames move, the
    earlier ones that share points with them are held."""
    local_nfev: int = 8
    """Most tried steps of each local adjustment."""
    final_nfev: int = 40
    """Most tried steps of the fragment's final adjustment."""
    ftol: float = 1e-5
    """Adjustments stop when a step gains less than this fraction of the cost."""
    refine: frozenset[str] = frozenset()
    """Intrinsics refined in the fragment's final adjustment."""


@dataclass
class GrowResult:
    """A reconstructed fragment."""

    recon: Reconstruction
    frames: list[int]
    """Frames registered, in the order they were added."""
    failed: list[int] = field(default_factory=list)
    """Frames of the set that could not be registered."""
    start_pair: tuple[int, int] = (-1, -1)
    rmse_px: float = 0.0
    """Root-mean-square reprojection error after the final adjustment (px)."""


def _local_adjust(table: TrackTable, recon: Reconstruction, order: list[int], opts: GrowOptions) -> None:
    """Adjust the last ``opts.local_window`` frames of ``order`` and the points they see, the
    earlier frames that see those points held; then reject outliers in ``order``."""
    moving = order[-opts.local_window :]
    held = order[: -opts.local_window] if len(order) > opts.local_window else order[:1]
    frames = order if len(order) <= opts.local_window else held + moving
    points_of = None if len(order) <= opts.local_window else moving
    adjust(table, recon, frames, fixed_frames=held, max_nfev=opts.local_nfev, ftol=opts.ftol, points_of=points_of)
    reject_outliers(table, recon, opts.max_error_px, np.asarray(frames))


def grow(
    table: TrackTable,
    frames: Sequence[int],
    params: NDArray[np.float64],
    opts: GrowOptions = GrowOptions(),
    usable: NDArray[np.bool_] | None = None,
) -> GrowResult | None:
    """Reconstruct ``frames`` (in their sequence order) with the intrinsics ``params`` as the start;
    ``None`` when no pair of them has a usable relative pose. ``usable`` (M,) bool: observations
    the fragment may use (default all; the loop-closure ones are kept for the global adjustment)."""
    frames = [int(f) for f in frames]
    recon = Reconstruction.empty(table, params)
    if usable is not None:
        recon.obs_ok = np.asarray(usable, dtype=bool).copy()
    rel = best_pair(table, recon.params, frames, opts.ransac_px, max_gap=opts.pair_max_gap)
    if rel is None:
        return None
    start_from_pair(table, recon, rel, opts.min_angle_deg, opts.max_error_px)
    order = [rel.a, rel.b]
    adjust(table, recon, order, fixed_frames=[rel.a], max_nfev=opts.local_nfev, ftol=opts.ftol)
    reject_outliers(table, recon, opts.max_error_px)
    pending = [f for f in frames if f not in order]
    failed: list[int] = []
    retried = False
    while pending:
        counts = [len(correspondences(table, recon, f)) for f in pending]
        f = pending[int(np.argmax(counts))]
        pending.remove(f)
        res = resect(table, recon, f, opts.ransac_px, min_inliers=opts.min_inliers)
        if res is None:
            failed.append(f)
        else:
            recon.rvecs[f], recon.tvecs[f], recon.registered[f] = res.rvec, res.tvec, True
            order.append(f)
            triangulate_tracks(table, recon, table.frame_tracks(f), opts.min_angle_deg, opts.max_error_px)
            _local_adjust(table, recon, order, opts)
        if not pending and failed and not retried:  # frames may succeed once their neighbours are in
            pending, failed, retried = failed, [], True
    triangulate_tracks(table, recon, None, opts.min_angle_deg, opts.max_error_px)
    adjust(table, recon, order, refine=opts.refine, fixed_frames=[rel.a], max_nfev=opts.final_nfev, ftol=opts.ftol)
    reject_outliers(table, recon, opts.max_error_px, np.asarray(order))
    triangulate_tracks(table, recon, None, opts.min_angle_deg, opts.max_error_px)
    summary = adjust(
        table, recon, order, refine=opts.refine, fixed_frames=[rel.a], max_nfev=opts.final_nfev, ftol=opts.ftol
    )
    return GrowResult(recon, order, failed, (rel.a, rel.b), summary.rmse_after)
