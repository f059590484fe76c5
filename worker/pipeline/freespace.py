"""Free-space carving from plane-sweep depth maps: the air that the colour test kept is cut away
where small-baseline stereo sees the surface behind it.

Voxel carving decides each voxel from a few widely spread views; where their colours agree by
chance (low contrast in shadow, the ground seen through low air, a face only the ends of the path
see) it keeps air. Neighbouring frames of the footage see the same surface from a few degrees
apart, where window correlation is reliable even on faint texture. For ``views`` reference frames
spread evenly over the sequence:

1. **Prior depth**: the depth map of the carved surface (its SurfaceNet, rendered by the colour
   stage's GL or NumPy sampler, option ``backend``) gives each pixel a depth ``d₀``.
2. **Plane sweep** (Collins 1996), per pixel along its own ray: depths ``d₀ + δ`` for δ from
   ``-nearer`` to ``deeper`` voxels (step ``step``); each depth's 3D point is projected into the
   partner frames (those whose direction from the centroid of the solid voxels tested is closest
   to each of ``partner_angles`` degrees from the reference's, two each: both sides of a path), the
   partner image is resampled there (``cv2.remap``), and the score is the mean over the
   partners of the zero-mean NCC over a ``window`` × ``window`` window (box filters; exposure
   and white balance cancel).
3. **Confidence**: a pixel's best depth counts when its score reaches ``min_score``, it is not at
   either end of the range, and it beats every depth more than two steps away by ``uniqueness``
   (a flat or ambiguous curve says nothing).
4. **Free-space votes** (the free-space constraint of volumetric fusion, Curless & Levoy 1996):
   a solid voxel projecting to a confident pixel votes *empty* when it lies more than ``margin``
   voxels in front of the measured depth, *surface* when within ``margin`` of it. A voxel is
   carved when at least ``votes`` reference frames vote it empty and more vote it empty than
   surface.
5. **Filling**: an empty voxel within ``fill`` + ``margin`` voxels of the solid that at least
   ``fill_votes`` references see behind their measured surface (and not behind the carved one),
   and more than see through it, is made solid again: the colour test carves stone too.

Then every pocket closed off from the outside (:func:`worker.pipeline.mesh.pockets`) is made
solid. The carve stage leaves none (a plane sweep removes surface voxels only, so its empty space
stays connected to the outside), so each is of this step's making: a void its votes carved inside
the solid (a wrong depth far behind the surface), or a hollow its filling closed over where
references measured a surface across it (the colour test carves stone too). What no reference
sees confidently keeps the colour test's decision; with no reference at all the volume is
unchanged.

Each reference's sweep and votes (:func:`reference_votes`) run on a worker thread while this
thread renders the next prior depth maps (its GL context is this thread's); the votes are added
in reference order, so the volume is the same as on one thread.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from worker.pipeline import threadpool
from worker.pipeline.colmap_io import CameraModel
from worker.pipeline.colour import View, make_sampler, read_frame, select_views
from worker.pipeline.colour_np import project
from worker.pipeline.configs.mesh import FreeSpaceConfig
from worker.pipeline.mesh import pockets, vertex_normals
from worker.pipeline.stage_io import read_calibration, read_frames

_MIN_STD = 2.0
"""Window standard deviations below this (grey levels; sensor noise) count as this much."""
_CROP_PAD = 8
"""Pixels kept around the prior depth map's footprint when a reference is cropped to it."""


def workspace_frames(root: Path) -> list[View] | None:
    """Every registered frame of the job workspace ``root`` in sequence order (the colour
    stage's views), ``None`` when it has no ``calibration/`` or frames."""
    if not (root / "calibration").is_dir() or not (root / "frames" / "index.json").is_file():
        return None
    return select_views(read_frames(root)["frames"], read_calibration(root), 0, {}, root / "frames")


class GreyCache:
    """(H, W) float32 grey images of the frames, read when first asked for; the ``capacity``
    most recently used are kept (the references go in sequence order and their partners are
    near them, so a few suffice: a float32 1080p frame takes 8 MB). ``images``: the frames'
    images given instead (all kept)."""

    def __init__(self, frames: list[View], images: list[NDArray[Any]] | None = None, capacity: int = 12) -> None:
        self._frames = frames
        self._capacity = capacity if images is None else max(capacity, len(images))
        self._grey: OrderedDict[int, NDArray[np.float32]] = OrderedDict()
        self._lock = threading.Lock()
        for i, img in enumerate(images or []):
            self._grey[i] = _grey(img)

    def __getitem__(self, i: int) -> NDArray[np.float32]:
        with self._lock:  # the references' worker threads share it
            if i in self._grey:
                self._grey.move_to_end(i)
                return self._grey[i]
        # decoded outside the lock (two threads may both decode a frame: the same pixels)
        grey = _grey(read_frame(self._frames[i]))  # StageError when unreadable or not its camera's size
        with self._lock:
            self._grey[i] = grey
            self._grey.move_to_end(i)
            while len(self._grey) > self._capacity:
                self._grey.popitem(last=False)
        return grey


def _grey(image: NDArray[Any]) -> NDArray[np.float32]:
    g = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return np.asarray(g, np.float32)


def reference_indices(count: int, n: int) -> list[int]:
    """``count`` frame indices spread evenly over ``n`` frames (all when ``count ≥ n``)."""
    if count >= n:
        return list(range(n))
    return sorted({round(x) for x in np.linspace(0, n - 1, count)})


def partner_indices(ref: int, frames: list[View], target: NDArray[np.float64], angles: tuple[float, ...]) -> list[int]:
    """The partners of frame ``ref`` (module docstring, step 2): for each of ``angles`` (degrees)
    the frame whose direction from ``target`` (3,) is closest to that angle from the reference's
    (none when that is beyond 2× or under ½× the angle), then among the frames at an angle within
    ±25 % of the first's the one farthest from it (the other side of the path)."""
    centres = np.array([f.pose.center for f in frames])
    d = centres - target
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(d @ d[ref], -1.0, 1.0)))
    angle[ref] = np.inf
    out: list[int] = []
    for a in angles:
        fit = np.abs(angle - a)
        fit[out] = np.inf
        first = int(np.argmin(fit))
        if not (0.5 * a <= angle[first] <= 2.0 * a):
            continue
        out.append(first)
        band = np.flatnonzero((np.abs(angle - angle[first]) <= 0.25 * angle[first]) & np.isfinite(fit))
        band = band[band != first]
        if len(band):
            out.append(int(band[np.argmax(np.linalg.norm(d[band] - d[first], axis=1))]))
    return out


def pixel_rays(camera: CameraModel, x0: int, y0: int, x1: int, y1: int) -> NDArray[np.float64]:
    """(h, w, 3) camera-frame rays with z = 1 through the pixels of the crop [x0, x1) × [y0, y1)
    (the RADIAL distortion undone, ``cv2.undistortPoints``)."""
    uu, vv = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
    pix = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    dist = np.array([camera.params[3], camera.params[4], 0.0, 0.0])
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)  # the default 5 steps leave ~0.6 px
    xy = cv2.undistortPoints(pix, camera.K, dist, None, None, None, criteria).reshape((*uu.shape, 2))
    return np.concatenate([xy, np.ones((*uu.shape, 1))], axis=2)


def pixel_maps(
    camera: CameraModel, ray_in: NDArray[np.float32], b: NDArray[np.float64], depth: NDArray[np.float32]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The (h, w) float32 pixel coordinates (x, y; far off the image behind the camera) in a
    partner frame of the reference points ``depth · ray + ...``: ``ray_in`` (h, w, 3) the
    reference's rays in the partner's frame, ``b`` (3,) the reference's centre there (the
    RADIAL model of :meth:`CameraModel.project`)."""
    f, cx, cy, k1, k2 = (float(x) for x in camera.params)
    x = depth * ray_in[..., 0] + np.float32(b[0])
    y = depth * ray_in[..., 1] + np.float32(b[1])
    z = depth * ray_in[..., 2] + np.float32(b[2])
    ahead = z > 1e-6
    inv = np.where(ahead, 1.0 / np.where(ahead, z, 1.0), 0.0).astype(np.float32)
    x *= inv
    y *= inv
    scale = np.float32(f)
    if k1 or k2:
        r2 = x * x + y * y
        scale = np.float32(f) * (1.0 + np.float32(k1) * r2 + np.float32(k2) * r2 * r2)
    mx = np.where(ahead, scale * x + np.float32(cx), np.float32(-1e6)).astype(np.float32)
    my = np.where(ahead, scale * y + np.float32(cy), np.float32(-1e6)).astype(np.float32)
    return mx, my


def _box(a: NDArray[Any], window: int) -> NDArray[np.float32]:
    return np.asarray(cv2.boxFilter(a, -1, (window, window), normalize=True, borderType=cv2.BORDER_REFLECT))


def sweep_depths(
    frames: list[View],
    grey: GreyCache,
    ref_index: int,
    partner_index: list[int],
    prior: NDArray[np.float32],
    deltas: NDArray[np.float64],
    cfg: FreeSpaceConfig,
) -> tuple[NDArray[np.float64], NDArray[np.bool_], tuple[int, int], NDArray[np.float64]]:
    """The plane sweep of the reference ``frames[ref_index]`` against ``frames[j]`` for j in
    ``partner_index`` (module docstring, steps 2–3) around its (H, W) prior depth map (``inf``
    off the surface); ``deltas`` (L,) world offsets along the depth. Returns, over the crop
    around the prior's footprint, the (h, w) measured depths, their (h, w) confidence, the
    crop's (x0, y0) and its (h, w) prior depths (0 off the surface)."""
    ref = frames[ref_index]
    pad = max(_CROP_PAD, cfg.window // 2 + 1)
    valid_full = np.isfinite(prior)
    rows, cols = np.flatnonzero(valid_full.any(axis=1)), np.flatnonzero(valid_full.any(axis=0))
    height, width = prior.shape
    y0, y1 = max(int(rows[0]) - pad, 0), min(int(rows[-1]) + pad + 1, height)
    x0, x1 = max(int(cols[0]) - pad, 0), min(int(cols[-1]) + pad + 1, width)
    valid = valid_full[y0:y1, x0:x1]
    d0 = np.where(valid, prior[y0:y1, x0:x1], 0.0).astype(np.float64)
    h, w = d0.shape
    rays = pixel_rays(ref.camera, x0, y0, x1, y1).reshape(-1, 3)
    image = np.ascontiguousarray(grey[ref_index][y0:y1, x0:x1])
    others = {j: grey[j] for j in partner_index}  # once per sweep, not per depth
    mean_i = _box(image, cfg.window)
    std_i = np.sqrt(np.maximum(_box(image * image, cfg.window) - mean_i * mean_i, _MIN_STD**2))
    scores = np.full((len(deltas), h, w), -2.0, np.float32)
    # partner_from_ref (R, t): x_partner = R x_ref + t, so a ray's point at depth d is d·(R r) + t
    moves = []
    for j in partner_index:
        partner_from_ref_r = frames[j].pose.R @ ref.pose.R.T
        partner_from_ref_t = frames[j].pose.t - partner_from_ref_r @ ref.pose.t
        moves.append(((rays @ partner_from_ref_r.T).reshape(h, w, 3).astype(np.float32), partner_from_ref_t))
    for k, delta in enumerate(deltas):
        depth = (d0 + delta).astype(np.float32)
        total = np.zeros((h, w), np.float32)
        count = np.zeros((h, w), np.float32)
        for j, (ray_in, t_in) in zip(partner_index, moves, strict=True):
            mx, my = pixel_maps(frames[j].camera, ray_in, t_in, depth)
            other = cv2.remap(others[j], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
            inside = _box((other >= 0).astype(np.float32), cfg.window) > 0.999
            other = np.maximum(other, 0.0)
            mean_o = _box(other, cfg.window)
            std_o = np.sqrt(np.maximum(_box(other * other, cfg.window) - mean_o * mean_o, _MIN_STD**2))
            ncc = (_box(image * other, cfg.window) - mean_i * mean_o) / (std_i * std_o)
            total += np.where(inside, ncc, 0.0)
            count += inside
        scored = (count >= 2) & (depth > 0)  # a point behind the reference: none
        scores[k] = np.where(scored, total / np.maximum(count, 1.0), -2.0)
    best = np.argmax(scores, axis=0)
    peak = np.take_along_axis(scores, best[None], axis=0)[0]
    rival = np.full((h, w), -2.0, np.float32)
    for k in range(len(deltas)):  # the best score more than two steps from the peak
        np.maximum(rival, np.where(np.abs(k - best) > 2, scores[k], -2.0), out=rival)
    confident = valid & (peak >= cfg.min_score) & (best > 0) & (best < len(deltas) - 1)
    confident &= peak - rival >= cfg.uniqueness
    return d0 + deltas[best], confident, (x0, y0), d0


def candidate_voxels(occupancy: NDArray[np.bool_], cfg: FreeSpaceConfig) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """(S, 3) indices of the solid voxels a reference can see through — within ``deeper`` +
    ``margin`` + 1 voxels of an empty one, beyond the box's border counting as empty as for the
    surface net (the sweep reaches no deeper) — and (E, 3) of the empty voxels within ``fill`` +
    ``margin`` of the solid (none when ``fill`` is 0). The distance transforms run on the
    solid's bounding box grown by the reach (memory ∝ that box)."""
    found = np.argwhere(occupancy)
    if len(found) == 0:
        return np.zeros((0, 3), np.intp), np.zeros((0, 3), np.intp)
    reach = int(np.ceil(cfg.fill + cfg.margin)) + 1
    lo = np.maximum(found.min(axis=0) - reach, 0)
    hi = np.minimum(found.max(axis=0) + reach + 1, occupancy.shape)
    crop = occupancy[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    # one empty layer around the crop: where it meets the box's border that is the outside; on
    # its other sides the crop's own empty margin lies nearer, so nothing changes there
    inner = ndimage.distance_transform_edt(np.pad(crop, 1))[1:-1, 1:-1, 1:-1] <= cfg.deeper + cfg.margin + 1
    solid = np.argwhere(crop & inner) + lo
    if cfg.fill <= 0:
        return solid, np.zeros((0, 3), np.intp)
    near = ndimage.distance_transform_edt(~crop) <= cfg.fill + cfg.margin
    return solid, np.argwhere(near & ~crop) + lo


@dataclass(frozen=True)
class ReferenceVotes:
    """What one reference frame's depth map says about the candidate voxels (module docstring,
    step 4): indices into the candidates of each vote."""

    confident_share: float
    """Confident pixels over the prior's footprint."""
    empty: NDArray[np.intp]
    """(A,) candidates more than ``margin`` voxels in front of the measured depth."""
    surface: NDArray[np.intp]
    """(B,) candidates within ``margin`` of it."""
    behind: NDArray[np.intp]
    """(C,) candidates behind it within ``fill`` + ``margin``, not hidden behind the carved surface."""


def reference_votes(
    frames: list[View],
    grey: GreyCache,
    ref_index: int,
    partner_index: list[int],
    prior: NDArray[np.float32],
    deltas: NDArray[np.float64],
    cfg: FreeSpaceConfig,
    points: NDArray[np.float64],
    voxel: float,
) -> ReferenceVotes:
    """The votes of reference ``frames[ref_index]`` on the (N, 3) world ``points`` of the
    candidate voxels (edge ``voxel``), from its plane sweep (:func:`sweep_depths`, same arguments)."""
    depth, confident, (x0, y0), d0 = sweep_depths(frames, grey, ref_index, partner_index, prior, deltas, cfg)
    share = float(confident.sum()) / max(int(np.isfinite(prior).sum()), 1)
    uv, z = project(frames[ref_index].camera, frames[ref_index].pose, points)
    px = np.floor(uv + 0.5).astype(np.int64) - np.array([x0, y0])
    h, w = depth.shape
    inb = np.flatnonzero((z > 0) & (px[:, 0] >= 0) & (px[:, 1] >= 0) & (px[:, 0] < w) & (px[:, 1] < h))
    inb = inb[confident[px[inb, 1], px[inb, 0]]]
    zi, measured = z[inb], depth[px[inb, 1], px[inb, 0]]
    margin, thickness = cfg.margin * voxel, (cfg.fill + cfg.margin) * voxel
    # behind the measured surface, within reach, and not hidden behind the carved one
    hidden = zi > d0[px[inb, 1], px[inb, 0]] + voxel
    return ReferenceVotes(
        share,
        inb[zi < measured - margin],
        inb[np.abs(zi - measured) <= margin],
        inb[(zi > measured + 0.5 * voxel) & (zi <= measured + thickness) & ~hidden],
    )


def carve_free_space(
    occupancy: NDArray[np.bool_],
    world_from_voxel: NDArray[np.float64],
    surface: tuple[NDArray[np.float64], NDArray[np.integer]],
    frames: list[View],
    cfg: FreeSpaceConfig,
    grey: GreyCache | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> tuple[NDArray[np.bool_], dict[str, Any]]:
    """The (X, Y, Z) occupancy with the voxels that stereo sees through removed (module
    docstring), and figures for the report. ``surface``: (V, 3) world vertices and (F, 3) faces
    of the carved solid's surface (the prior depth); ``world_from_voxel`` (4, 4); ``progress``
    is told the share of references done."""
    t0 = time.perf_counter()
    grey = grey if grey is not None else GreyCache(frames)
    voxel = float(np.cbrt(abs(np.linalg.det(world_from_voxel[:3, :3]))))
    solid, shell = candidate_voxels(occupancy, cfg)
    index = np.concatenate([solid, shell])
    points = index.astype(np.float64) @ world_from_voxel[:3, :3].T + world_from_voxel[:3, 3]
    target = points[: len(solid)].mean(axis=0)
    empty = np.zeros(len(index), np.int32)
    on_surface = np.zeros(len(index), np.int32)
    behind = np.zeros(len(index), np.int32)
    deltas = np.arange(-cfg.nearer, cfg.deeper + 1e-9, cfg.step) * voxel
    vertices, faces = surface
    sampler, backend = make_sampler(cfg.backend, vertices, faces, vertices, vertex_normals(vertices, faces), 1)
    refs = reference_indices(cfg.views, len(frames)) if len(index) else []
    confident_share: list[float] = []
    used = 0
    threads = max(1, threadpool.THREADS)
    pending: deque[Future[ReferenceVotes]] = deque()  # at most `threads` + 1 in flight

    def add_votes() -> None:
        votes = pending.popleft().result()
        confident_share.append(votes.confident_share)
        empty[votes.empty] += 1
        on_surface[votes.surface] += 1
        behind[votes.behind] += 1

    pool = ThreadPoolExecutor(max_workers=threads)
    try:
        # the prior depth maps rendered here (the sampler's GL context is this thread's), each
        # reference's sweep and votes on a worker thread meanwhile (OpenCV and NumPy's large array
        # loops release the GIL); the votes added up in reference order: the same as one thread
        for done, r in enumerate(refs):
            if progress is not None:
                progress(done / len(refs), f"stereo depth map {done + 1} of {len(refs)} (frame {r + 1})")
            partners = partner_indices(r, frames, target, cfg.partner_angles)
            prior = sampler.depth_map(frames[r].camera, frames[r].pose)
            if len(partners) < 2 or not np.isfinite(prior).any():
                continue
            used += 1
            pending.append(pool.submit(reference_votes, frames, grey, r, partners, prior, deltas, cfg, points, voxel))
            while len(pending) > threads:
                add_votes()
        while pending:
            add_votes()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        sampler.release()
    n = len(solid)
    carve = (empty[:n] >= cfg.votes) & (empty[:n] > on_surface[:n])
    fill = (behind[n:] >= cfg.fill_votes) & (behind[n:] > empty[n:])
    out = occupancy.copy()
    out[tuple(solid[carve].T)] = False
    out[tuple(shell[fill].T)] = True
    closed = pockets(out) if used else np.zeros_like(out)
    out |= closed
    report = {
        "backend": backend,
        "references": used,
        "confident_share_median": round(float(np.median(confident_share)), 4) if confident_share else 0.0,
        "voxels_carved": int(np.count_nonzero(occupancy & ~out)),
        "voxels_filled": int(np.count_nonzero(out & ~occupancy)),
        "pocket_voxels_closed": {
            "carved_here": int(np.count_nonzero(closed & occupancy)),
            "hollow": int(np.count_nonzero(closed & ~occupancy)),
        },
        "solid_tested": n,
        "solid_before": int(np.count_nonzero(occupancy)),
        "time_s": round(time.perf_counter() - t0, 3),
    }
    return out, report
