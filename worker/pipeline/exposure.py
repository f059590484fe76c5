"""The ``exposure`` stage: a per-frame, per-channel colour gain that undoes the camcorder's
auto-exposure and white-balance drift (Sainz et al. 2003 name it as what breaks carving).

Model: the colour of tracked point p in frame f is ``c[p, f] = e[f] * a[p]`` per channel, with
``e`` the frame's exposure relative to a reference frame and ``a`` the point's colour there. In
logarithms this is a two-way additive model, fitted by iteratively reweighted least
squares with a Cauchy loss (Holland & Welsch 1977), which shrugs off occlusions, specularities
and sliding tracks. The stored
``gain`` is ``1 / e``: multiplying a frame's pixel values by it brings the frame to the reference.

Output ``exposure/gains.json``::

    {"reference": 17, "channels": "bgr",
     "frames": [{"index": 0, "name": "frame_00001.png", "gain": [gb, gg, gr], "exposure": [eb, eg, er],
                 "samples": 231}, ...]}

Frames without enough samples get the gain interpolated from their neighbours.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from worker.pipeline.configs.exposure import ExposureConfig
from worker.pipeline.registry import ProgressFn
from worker.pipeline.runner import StageError
from worker.pipeline.track_quality import load_tracks
from worker.pipeline.workspace import read_json, write_json_atomic

MIN_SAMPLES = 10
"""A frame needs this many usable track samples for its own gain."""

READ_THREADS = 2
"""Frames decoded and sampled at once."""


def sample_colours(image: NDArray[Any], xy: NDArray[np.float32], radius: int) -> NDArray[np.float64]:
    """(N, 3) mean BGR colour of a (2r+1)² box around each (N, 2) point (NaN when off the image)."""
    h, w = image.shape[:2]
    k = 2 * radius + 1
    box = (
        cv2.blur(image.astype(np.float32), (k, k), borderType=cv2.BORDER_REFLECT)
        if radius
        else image.astype(np.float32)
    )
    ix = np.rint(xy[:, 0]).astype(np.int64)
    iy = np.rint(xy[:, 1]).astype(np.int64)
    inside = (ix >= radius) & (iy >= radius) & (ix < w - radius) & (iy < h - radius)
    out = np.full((len(xy), 3), np.nan)
    out[inside] = box[iy[inside], ix[inside]]
    return out


def colour_table(
    root: Path, frames: list[dict[str, Any]], tracks: dict[str, NDArray[Any]], cfg: ExposureConfig, progress: ProgressFn
) -> NDArray[np.float64]:
    """(T, F, 3) colour of each track in each frame (NaN where unobserved or unusable)."""
    tid, frame, xy = tracks["track_id"], tracks["frame"], tracks["xy"]
    n_tracks = int(tid.max()) + 1 if len(tid) else 0
    table = np.full((n_tracks, len(frames), 3), np.nan)

    def sample(f: int) -> NDArray[np.float64] | None:
        sel = frame == f
        if not sel.any():
            return None
        image = cv2.imread(str(root / "frames" / frames[f]["file"]), cv2.IMREAD_COLOR)
        if image is None:
            raise StageError(f"frame {frames[f]['file']} cannot be read")
        colours = sample_colours(image, xy[sel], cfg.patch_radius)
        bad = np.any((colours < cfg.min_level) | (colours > cfg.max_level), axis=1)
        colours[bad] = np.nan
        return colours

    # decoding and blurring release the GIL: two frames at a time, in order
    with ThreadPoolExecutor(max_workers=READ_THREADS) as pool:
        for f, colours in enumerate(pool.map(sample, range(len(frames)))):
            if colours is not None:
                table[tid[frame == f], f] = colours
            if f % 10 == 0:
                progress(0.8 * f / len(frames), f"sampling colours: frame {f + 1}/{len(frames)}")
    return table


def fit_log_exposure(
    log_c: NDArray[np.float64], reference: int, iterations: int, scale: float = 0.05
) -> NDArray[np.float64]:
    """Fit ``log_c[p, f] = log_e[f] + log_a[p]`` (one channel, NaN = missing) by robust least squares:
    iteratively reweighted (Cauchy weights, ``scale`` in log units ≈ 5 %) exact solves with
    ``log_e[reference] = 0``. Returns (F,) ``log_e`` (NaN for frames with no data).

    Each solve eliminates the points from the normal equations (the Schur complement on the
    frames, as in bundle adjustment): with ``B[p, f]`` the weight of point p in frame f, ``W``
    the points' and ``D`` the frames' weight sums, ``(D − Bᵀ W⁻¹ B) e = c − Bᵀ W⁻¹ b`` is an
    F × F system, sparse (frames share points with their neighbours only), solved directly by a
    sparse LU (240 frames: milliseconds, where an iterative solver over frames and points took
    seconds).

    A direct solve matters: alternating medians (median polish) only pass information one frame
    per sweep along the chain of overlapping tracks and leave a drift that grows along the video.
    """
    from scipy.sparse import csr_matrix, diags, identity
    from scipy.sparse.linalg import spsolve

    n_points, n_frames = log_c.shape
    p_idx, f_idx = np.nonzero(np.isfinite(log_c))
    values = log_c[p_idx, f_idx]
    weights = np.ones(len(values))
    e = np.zeros(n_frames)
    seen = np.zeros(n_frames, bool)
    seen[f_idx] = True
    free = seen.copy()
    free[reference] = False  # log_e[reference] = 0
    for _ in range(max(iterations // 4, 2)):
        B = csr_matrix((weights, (p_idx, f_idx)), shape=(n_points, n_frames))
        W = np.asarray(B.sum(axis=1)).ravel()
        D = np.asarray(B.sum(axis=0)).ravel()
        b = np.bincount(p_idx, weights=weights * values, minlength=n_points)
        c = np.bincount(f_idx, weights=weights * values, minlength=n_frames)
        inv_w = np.where(W > 0, 1.0 / np.maximum(W, 1e-300), 0.0)
        scaled = B.multiply(inv_w[:, None]).tocsr()  # W⁻¹ B
        S = (diags(D) - B.T @ scaled).tocsc()  # sparse: a video's frames overlap their neighbours only
        rhs = c - scaled.T @ b
        S_ff = S[free][:, free]
        ridge = 1e-12 * max(float(np.abs(S_ff.diagonal()).max(initial=1.0)), 1.0)
        e = np.zeros(n_frames)
        e[free] = spsolve((S_ff + ridge * identity(int(free.sum()), format="csc")).tocsc(), rhs[free])
        a = inv_w * (b - B @ e)
        resid = e[f_idx] + a[p_idx] - values
        weights = 1.0 / (1.0 + (resid / scale) ** 2)
    log_e = e.copy()
    log_e[~seen] = np.nan
    return log_e


def fill_missing(values: NDArray[np.float64]) -> NDArray[np.float64]:
    """Linearly interpolate NaNs of an (F,) series from their neighbours (constant at the ends)."""
    ok = np.isfinite(values)
    if not ok.any():
        return np.zeros_like(values)
    idx = np.arange(len(values))
    return np.interp(idx, idx[ok], values[ok])


def running_median(values: NDArray[np.float64], half: int) -> NDArray[np.float64]:
    """Running median of an (F,) series over ±``half`` frames."""
    if half == 0:
        return values
    padded = np.pad(values, half, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
    return np.median(windows, axis=1)


def estimate_exposure(
    table: NDArray[np.float64], cfg: ExposureConfig
) -> tuple[NDArray[np.float64], int, NDArray[np.int64]]:
    """(F, 3) exposure of each frame relative to the reference, the reference frame, and the
    (F,) usable sample counts."""
    usable = np.all(np.isfinite(table), axis=2)
    counts = usable.sum(axis=0)
    if counts.max(initial=0) < MIN_SAMPLES:
        raise StageError("too few tracked points with usable colours to estimate exposure")
    reference = int(np.argmax(counts))
    log_c = np.log(np.where(np.isfinite(table), np.maximum(table, 1e-3), np.nan))
    log_c[:, counts < MIN_SAMPLES] = np.nan
    exposure = np.ones((table.shape[1], 3))
    for c in range(3):
        log_e = fill_missing(fit_log_exposure(log_c[:, :, c], reference, cfg.iterations))
        exposure[:, c] = np.exp(running_median(log_e, cfg.smoothing_frames))
    return exposure, reference, counts


def run(root: Path, out: Path, cfg: ExposureConfig, progress: ProgressFn) -> dict[str, Any]:
    """Estimate per-frame gains from the tracks' colours and write ``out/exposure/gains.json``."""
    frames = read_json(root / "frames" / "index.json")["frames"]
    if cfg.enabled:
        tracks = load_tracks(root)
        table = colour_table(root, frames, tracks, cfg, progress)
        exposure, reference, counts = estimate_exposure(table, cfg)
    else:
        exposure, reference, counts = np.ones((len(frames), 3)), 0, np.zeros(len(frames), np.int64)
    gains = 1.0 / exposure
    folder = out / "exposure"
    folder.mkdir(parents=True)
    write_json_atomic(
        folder / "gains.json",
        {
            "reference": reference,
            "channels": "bgr",
            "frames": [
                {
                    "index": i,
                    "name": f["name"],
                    "gain": gains[i].round(6).tolist(),
                    "exposure": exposure[i].round(6).tolist(),
                    "samples": int(counts[i]),
                }
                for i, f in enumerate(frames)
            ],
        },
    )
    return {
        "enabled": cfg.enabled,
        "reference": reference,
        "series": {  # plot-ready: one value per frame and channel (RGB order for people)
            "frame": [int(f["index"]) for f in frames],
            "exposure_r": exposure[:, 2].round(5).tolist(),
            "exposure_g": exposure[:, 1].round(5).tolist(),
            "exposure_b": exposure[:, 0].round(5).tolist(),
            "samples": counts.tolist(),
        },
        "exposure_range": [float(exposure.min()), float(exposure.max())],
    }
