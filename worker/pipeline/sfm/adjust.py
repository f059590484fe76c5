"""Bundle adjustment of a :class:`Reconstruction` (through ``sfm/bundle.py``) and outlier rejection
by reprojection error."""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.sfm.bundle import (
    BundleOptions,
    BundleProblem,
    IntrinsicsCovariance,
    bundle_adjust,
    intrinsics_covariance,
    predicted_decrease,
)
from worker.pipeline.sfm.reconstruction import Reconstruction
from worker.pipeline.sfm.tracks import TrackTable

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AdjustSummary:
    """What one adjustment did."""

    cameras: int
    points: int
    observations: int
    rmse_before: float
    """Root-mean-square reprojection error (px) before."""
    rmse_after: float
    """Root-mean-square reprojection error (px) after."""
    time_s: float
    nfev: int = 0
    """Steps tried by the solver."""
    message: str = ""
    """Why the solver stopped."""


def adjust(
    table: TrackTable,
    recon: Reconstruction,
    frames: Iterable[int] | None = None,
    refine: frozenset[str] = frozenset(),
    fixed_frames: Iterable[int] = (),
    loss_scale_px: float = 1.0,
    max_nfev: int = 50,
    k_bound: float = 0.5,
    ftol: float = 1e-8,
    points_of: Iterable[int] | None = None,
) -> AdjustSummary:
    """Jointly refine the poses of the registered ``frames`` (all when ``None``), the points they see
    (two observations or more among them) and the intrinsics named in ``refine`` (``"f"``, ``"pp"``,
    ``"k1"``, ``"k2"``), in place, with a Huber loss of scale ``loss_scale_px``. Poses of
    ``fixed_frames`` are held (the gauge; with a single held frame the solver also holds the
    scale). Stops after ``max_nfev`` tried steps or when a step gains less than ``ftol`` of the cost.

    ``points_of``: adjust only the points that these frames (the moving ones) see, with all their
    observations in ``frames``; a point seen by held frames alone is coupled to nothing that moves
    (a local bundle adjustment, as in Mouragnon et al., CVPR 2006), so leaving it out changes the
    moving poses only through the shared damping and stopping test."""
    built = _problem(table, recon, frames, fixed_frames, points_of)
    if built is None:
        return AdjustSummary(0, 0, 0, 0.0, 0.0, 0.0)
    problem, cam_frames, pt_tracks, fixed = built
    options = BundleOptions(
        refine=frozenset(refine),
        fixed_cameras=fixed,
        loss="huber",
        loss_scale_px=loss_scale_px,
        k_bounds=k_bound,
        max_nfev=max_nfev,
        ftol=ftol,
    )
    result = bundle_adjust(problem, options)
    out = result.problem
    recon.params = np.asarray(out.params, dtype=np.float64).copy()
    recon.rvecs[cam_frames] = out.rvecs
    recon.tvecs[cam_frames] = out.tvecs
    recon.points[pt_tracks] = out.points
    log.debug(
        "BA %d cams %d pts %d obs refine=%s: rmse %.4f -> %.4f px, %d steps, %.2f s (%s)",
        len(cam_frames),
        len(pt_tracks),
        len(problem.obs_cam),
        sorted(refine),
        result.rmse_before,
        result.rmse_after,
        result.nfev,
        result.time_s,
        result.message,
    )
    return AdjustSummary(
        cameras=len(cam_frames),
        points=len(pt_tracks),
        observations=len(problem.obs_cam),
        rmse_before=float(result.rmse_before),
        rmse_after=float(result.rmse_after),
        time_s=float(result.time_s),
        nfev=int(result.nfev),
        message=str(result.message),
    )


class _Built(NamedTuple):
    problem: BundleProblem
    cam_frames: NDArray[np.int64]  # (C,) frame of each camera of the problem
    pt_tracks: NDArray[np.int64]  # (P,) track of each point of the problem
    fixed: tuple[int, ...]  # held cameras (problem indices)


def _problem(
    table: TrackTable,
    recon: Reconstruction,
    frames: Iterable[int] | None,
    fixed_frames: Iterable[int],
    points_of: Iterable[int] | None,
) -> _Built | None:
    """The bundle problem of :func:`adjust` (its arguments), None without observations."""
    sel = None if frames is None else np.fromiter(frames, dtype=np.int64)
    obs = recon.active_obs(table, sel)
    tracks = table.track[obs]
    counts = np.bincount(tracks, minlength=len(recon.has_point))
    keep = counts[tracks] >= 2
    if points_of is not None:
        moving = np.zeros(table.n_frames, bool)
        moving[np.fromiter(points_of, dtype=np.int64)] = True
        seen = np.zeros(len(recon.has_point), bool)
        seen[tracks[moving[table.frame[obs]]]] = True
        keep &= seen[tracks]
    obs = obs[keep]
    if len(obs) == 0:
        return None
    cam_frames, obs_cam = np.unique(table.frame[obs], return_inverse=True)
    pt_tracks, obs_pt = np.unique(table.track[obs], return_inverse=True)
    fixed_set = set(int(f) for f in fixed_frames)
    fixed = tuple(int(i) for i, f in enumerate(cam_frames) if int(f) in fixed_set)
    problem = BundleProblem(
        params=recon.params.copy(),
        rvecs=recon.rvecs[cam_frames].copy(),
        tvecs=recon.tvecs[cam_frames].copy(),
        points=recon.points[pt_tracks].copy(),
        obs_cam=obs_cam.astype(np.int64),
        obs_pt=obs_pt.astype(np.int64),
        obs_xy=table.xy[obs].copy(),
    )
    return _Built(problem, cam_frames, pt_tracks, fixed)


def _at_rest(
    table: TrackTable, recon: Reconstruction, refine: frozenset[str], fixed_frames: Iterable[int], **options: Any
) -> tuple[BundleProblem, BundleOptions] | None:
    """The bundle problem of the adjusted ``recon`` (every registered frame, the gauge of
    :func:`adjust` with ``fixed_frames``) and the Huber options that free ``refine`` (and the
    other ``options``), for the analyses at its optimum; None without observations."""
    built = _problem(table, recon, None, fixed_frames, None)
    if built is None:
        return None
    return built.problem, BundleOptions(refine=frozenset(refine), fixed_cameras=built.fixed, loss="huber", **options)


def intrinsics_uncertainty(
    table: TrackTable,
    recon: Reconstruction,
    refine: frozenset[str],
    fixed_frames: Iterable[int] = (),
    loss_scale_px: float = 1.0,
) -> IntrinsicsCovariance | None:
    """Marginal covariance of the intrinsics named in ``refine`` at the adjusted ``recon`` (every
    registered frame, the gauge of :func:`adjust` with ``fixed_frames``; see
    :func:`~worker.pipeline.sfm.bundle.intrinsics_covariance`); None without observations or when
    the normal equations are singular."""
    rest = _at_rest(table, recon, refine, fixed_frames, loss_scale_px=loss_scale_px)
    if rest is None:
        return None
    try:
        return intrinsics_covariance(*rest)
    except ValueError:
        return None


def score_gain(
    table: TrackTable,
    recon: Reconstruction,
    refine: frozenset[str],
    fixed_frames: Iterable[int] = (),
    loss_scale_px: float = 1.0,
    k_bound: float = 0.5,
) -> float | None:
    """The fraction of the robust cost of the adjusted ``recon`` (every registered frame, the gauge
    of :func:`adjust` with ``fixed_frames``) that freeing the intrinsics named in ``refine`` could
    remove, to second order: the score test of
    :func:`~worker.pipeline.sfm.bundle.predicted_decrease`, one linearisation instead of an
    adjustment. None without observations or when the normal equations are singular."""
    rest = _at_rest(table, recon, refine, fixed_frames, loss_scale_px=loss_scale_px, k_bounds=k_bound)
    if rest is None:
        return None
    try:
        cost, decrease = predicted_decrease(*rest)
    except ValueError:
        return None
    return decrease / cost if cost > 0 else None


def reject_outliers(
    table: TrackTable, recon: Reconstruction, max_error_px: float, frames: NDArray[np.int64] | None = None
) -> int:
    """Mark active observations (in ``frames`` when given) whose reprojection error exceeds
    ``max_error_px`` or whose point lies behind the camera as rejected, then drop points left with
    fewer than two observations. Returns the number of observations rejected."""
    obs = recon.active_obs(table, frames)
    if len(obs) == 0:
        return 0
    bad = (recon.errors(table, obs) > max_error_px) | (recon.depths(table, obs) <= 0)
    recon.obs_ok[obs[bad]] = False
    recon.drop_weak_points(table)
    return int(bad.sum())
