"""Key-frame selection from the tracks alone (Pollefeys et al., "Visual modeling with a hand-held
camera", IJCV 2004, §3; Torr's GRIC, "Geometric motion segmentation and model selection", Phil.
Trans. R. Soc. A 1998).

Walking along the sequence from the last key-frame ``k``, frame ``j`` becomes the next key-frame
as soon as the epipolar geometry explains its tracks better than a homography does (GRIC of F
below GRIC of H: there is parallax to triangulate from) and the median track displacement is at
least ``min_disparity_px``; if the tracks shared with ``k`` would drop below ``min_shared_ratio``
of the tracks of ``k`` (or ``min_shared``) first, the last frame that still shares enough is taken,
so that consecutive key-frames always chain. An image set makes every image a key-frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from worker.pipeline.geometry import sampson_distance
from worker.pipeline.sfm.tracks import TrackTable


@dataclass(frozen=True)
class KeyframeOptions:
    """Rules of the key-frame choice."""

    min_shared_ratio: float = 0.6
    """Tracks shared with the previous key-frame, as a fraction of its tracks, below which the chain
    would weaken."""
    min_shared: int = 40
    """Fewest tracks shared with the previous key-frame."""
    min_disparity: float = 0.015
    """Smallest median displacement of the shared tracks for a parallax key-frame, as a fraction of
    the image diagonal."""
    max_gap: int = 30
    """Most frames between two key-frames."""
    sigma_px: float = 0.5
    """Assumed track noise in GRIC (px)."""


@dataclass(frozen=True)
class Keyframe:
    """A chosen key-frame and why."""

    frame: int
    reason: str
    """``start``, ``parallax``, ``continuity``, ``max_gap``, ``image set`` or ``segment start``."""
    shared: int
    """Tracks shared with the previous key-frame (0 for the first)."""
    gric_h_minus_f: float
    """GRIC(H) − GRIC(F) against the previous key-frame (> 0: F preferred, i.e. parallax)."""
    disparity_px: float
    """Median displacement of the shared tracks (px)."""

    def describe(self) -> str:
        if self.reason in ("start", "image set", "segment start"):
            return self.reason
        return (
            f"{self.reason}: {self.shared} shared tracks, GRIC(H)−GRIC(F) = {self.gric_h_minus_f:.0f}, "
            f"median disparity {self.disparity_px:.1f} px"
        )


def gric(e2: NDArray[np.float64], sigma: float, d: int, k: int, r: int = 4) -> float:
    """Torr's Geometric Robust Information Criterion of a model with manifold dimension ``d`` and
    ``k`` parameters over data of dimension ``r`` (4 for two-view correspondences), given the (N,)
    squared residuals ``e2`` (px²): ``Σ min(e²/σ², 2(r − d)) + N d ln r + k ln(r N)``."""
    n = len(e2)
    return float(np.sum(np.minimum(e2 / sigma**2, 2.0 * (r - d))) + n * d * np.log(r) + k * np.log(r * n))


def pair_gric(x1: NDArray[np.float64], x2: NDArray[np.float64], sigma: float) -> float:
    """GRIC(H) − GRIC(F) for the (N, 2) correspondences ``x1 ↔ x2`` (RANSAC fits of both models;
    the homography's error is the mean of the two squared transfer errors, F's the squared Sampson
    distance). Positive when the fundamental matrix is the better model."""
    if len(x1) < 12:
        return -np.inf
    H, _ = cv2.findHomography(x1, x2, cv2.RANSAC, 3.0 * sigma)
    F, _ = cv2.findFundamentalMat(x1, x2, cv2.FM_RANSAC, 2.0 * sigma, 0.999)
    if H is None or F is None or F.shape[0] < 3:
        return -np.inf
    fwd = cv2.perspectiveTransform(x1.reshape(-1, 1, 2), H).reshape(-1, 2)
    bwd = cv2.perspectiveTransform(x2.reshape(-1, 1, 2), np.linalg.inv(H)).reshape(-1, 2)
    eh = 0.5 * (np.sum((fwd - x2) ** 2, axis=1) + np.sum((bwd - x1) ** 2, axis=1))
    ef = sampson_distance(F[:3], x1, x2) ** 2
    return gric(eh, sigma, 2, 8) - gric(ef, sigma, 3, 7)


def _shared_disparity(table: TrackTable, a: int, b: int) -> tuple[int, float]:
    """Tracks shared by frames ``a`` and ``b`` and their median displacement (px)."""
    ia, ib = table.shared(a, b)
    if len(ia) == 0:
        return 0, 0.0
    return len(ia), float(np.median(np.linalg.norm(table.xy[ia] - table.xy[ib], axis=1)))


def _gric_h_minus_f(table: TrackTable, a: int, b: int, sigma: float) -> float:
    """:func:`pair_gric` of the tracks shared by frames ``a`` and ``b``."""
    ia, ib = table.shared(a, b)
    return pair_gric(table.xy[ia], table.xy[ib], sigma) if len(ia) else -np.inf


def _keyframe(
    table: TrackTable, k: int, j: int, reason: str, shared: int, disp: float, sigma: float, known: dict[int, float]
) -> Keyframe:
    """Key-frame ``j`` chosen after ``k`` for ``reason``, with its GRIC difference for the report
    (from ``known``, frame → GRIC(H) − GRIC(F) against ``k`` already fitted, where it is there)."""
    dg = known[j] if j in known else _gric_h_minus_f(table, k, j, sigma)
    return Keyframe(j, reason, shared, dg, disp)


def select_keyframes(
    table: TrackTable, is_video: bool, diagonal_px: float, opts: KeyframeOptions = KeyframeOptions()
) -> list[Keyframe]:
    """Key-frames of the sequence, in order (see the module docstring)."""
    if not is_video:  # every image, tracked or not: the stage matches image sets again
        return [Keyframe(f, "image set", 0, 0.0, 0.0) for f in range(table.n_frames)]
    frames = [f for f in range(table.n_frames) if table.obs_per_frame[f] > 0]
    if not frames:
        return []
    out = [Keyframe(frames[0], "start", 0, 0.0, 0.0)]
    k = frames[0]
    while True:
        n_k = int(table.obs_per_frame[k])
        need = max(opts.min_shared, int(np.ceil(opts.min_shared_ratio * n_k)))
        last_ok: tuple[int, int, float] | None = None  # (frame, shared, disparity)
        fitted: dict[int, float] = {}  # frame → GRIC(H) − GRIC(F) against k, where computed
        chosen: Keyframe | None = None
        j = k + 1
        while j < table.n_frames:
            shared, disp = _shared_disparity(table, k, j)
            if shared < need:
                if last_ok is not None:
                    chosen = _keyframe(
                        table, k, last_ok[0], "continuity", last_ok[1], last_ok[2], opts.sigma_px, fitted
                    )
                elif shared >= 8:
                    chosen = _keyframe(table, k, j, "continuity", shared, disp, opts.sigma_px, fitted)
                else:  # the chain breaks: the next frame with tracks starts a new segment
                    nxt = next((f for f in frames if f > k), None)
                    chosen = Keyframe(nxt, "segment start", 0, 0.0, 0.0) if nxt is not None else None
                break
            # the GRIC fits (two RANSACs) only where the disparity test passes: the same choice
            if disp >= opts.min_disparity * diagonal_px:
                dg = fitted[j] = _gric_h_minus_f(table, k, j, opts.sigma_px)
                if dg > 0:
                    chosen = Keyframe(j, "parallax", shared, dg, disp)
                    break
            if j - k >= opts.max_gap:
                chosen = _keyframe(table, k, j, "max_gap", shared, disp, opts.sigma_px, fitted)
                break
            last_ok = (j, shared, disp)
            j += 1
        if chosen is None:
            if last_ok is not None and last_ok[0] != k:  # the sequence ended: keep its last frame
                out.append(_keyframe(table, k, last_ok[0], "end", last_ok[1], last_ok[2], opts.sigma_px, fitted))
            break
        out.append(chosen)
        k = chosen.frame
    return out
