"""Two-view start of a reconstruction: the relative pose of two frames from the essential matrix
under the current focal guess (Nistér's five-point solver in MAGSAC++, Barath et al. CVPR 2020, ``cv2.findEssentialMat``;
cheirality by ``cv2.recoverPose``), choice of the best pair, and the first points."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from worker.pipeline.sfm.camera import normalise
from worker.pipeline.sfm.reconstruction import Reconstruction
from worker.pipeline.sfm.tracks import TrackTable
from worker.pipeline.sfm.triangulate import triangulate_tracks


@dataclass(frozen=True)
class RelativePose:
    """The pose of frame ``b`` relative to frame ``a`` (``x_b = R x_a + t``, ``|t| = 1``)."""

    a: int
    b: int
    R: NDArray[np.float64]
    """(3, 3) float64 rotation b_from_a."""
    t: NDArray[np.float64]
    """(3,) float64 unit translation b_from_a."""
    inliers: NDArray[np.int64]
    """(K,) int64 track ids consistent with the pose (in front of both cameras)."""
    shared: int
    """Tracks seen in both frames."""
    median_angle_deg: float
    """Median triangulation angle of the inliers (degrees)."""

    @property
    def score(self) -> float:
        """Inliers weighted by parallax: a pair with more than 4° median angle counts in full."""
        return float(len(self.inliers) * min(1.0, self.median_angle_deg / 4.0))


def relative_pose(
    table: TrackTable, params: NDArray[np.float64], a: int, b: int, threshold_px: float, min_inliers: int = 15
) -> RelativePose | None:
    """Relative pose of frames ``a`` and ``b`` from their shared tracks with the intrinsics
    ``params`` (RANSAC threshold ``threshold_px`` in pixels); ``None`` with too few inliers."""
    ia, ib = table.shared(a, b)
    if len(ia) < max(min_inliers, 8):
        return None
    ua, ub = normalise(params, table.xy[ia]), normalise(params, table.xy[ib])
    eye = np.eye(3)
    E, mask = cv2.findEssentialMat(ua, ub, eye, method=cv2.USAC_MAGSAC, prob=0.9999, threshold=threshold_px / params[0])
    if E is None or mask is None:
        return None
    best: tuple[int, NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]] | None = None
    for k in range(0, E.shape[0] // 3):  # the five-point solver may return several solutions
        m = mask.copy()
        n, R, t, m2 = cv2.recoverPose(E[3 * k : 3 * k + 3], ua, ub, eye, mask=m)
        if best is None or n > best[0]:
            best = (int(n), np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3), m2.reshape(-1) > 0)
    if best is None or best[0] < min_inliers:
        return None
    _, R, t, inl = best
    ra = np.hstack([ua[inl], np.ones((int(inl.sum()), 1))])
    rb = np.hstack([ub[inl], np.ones((int(inl.sum()), 1))]) @ R  # Rᵀ r_b, in frame a
    cos = np.sum(ra * rb, axis=1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1))
    angle = float(np.degrees(np.median(np.arccos(np.clip(cos, -1, 1)))))
    return RelativePose(a, b, R, t, table.track[ia[inl]], len(ia), angle)


def best_pair(
    table: TrackTable,
    params: NDArray[np.float64],
    frames: Sequence[int],
    threshold_px: float,
    max_gap: int = 4,
    min_shared: int = 20,
) -> RelativePose | None:
    """The pair of ``frames`` (at most ``max_gap`` apart in their order) with the highest
    :attr:`RelativePose.score` (the first in that order among equals), or ``None`` when no pair
    has a usable relative pose.

    Branch and bound: a pair's score is at most its shared tracks (its inliers are among them), so
    the pairs are tried by decreasing shared tracks and the search stops at the first whose shared
    tracks are below the best score so far; the same pair as trying them all (templeRing: 1–3
    relative poses of 14–34 candidate pairs)."""
    candidates: list[tuple[int, int, int, int]] = []  # (−shared, order, a, b)
    for i, a in enumerate(frames):
        for b in frames[i + 1 : i + 1 + max_gap]:
            shared = table.n_shared(a, b)
            if shared >= min_shared:
                candidates.append((-shared, len(candidates), a, b))
    best: tuple[RelativePose, int] | None = None
    for neg_shared, order, a, b in sorted(candidates):
        if best is not None and -neg_shared < best[0].score:
            break
        rel = relative_pose(table, params, a, b, threshold_px)
        if rel is not None and (best is None or (rel.score, -order) > (best[0].score, -best[1])):
            best = (rel, order)
    return None if best is None else best[0]


def start_from_pair(
    table: TrackTable, recon: Reconstruction, rel: RelativePose, min_angle_deg: float, max_error_px: float
) -> int:
    """Register ``rel.a`` at the origin and ``rel.b`` at ``(R, t)``, triangulate the inlier tracks
    (in place); returns the number of points."""
    recon.set_pose(rel.a, np.eye(3), np.zeros(3))
    recon.set_pose(rel.b, rel.R, rel.t)
    return triangulate_tracks(table, recon, rel.inliers, min_angle_deg=min_angle_deg, max_error_px=max_error_px)
