"""Loop closure: when the camera comes back to where it started (an orbit), the tracks of the last
key-frames and those of the first never meet, and the accumulated drift stays in the result.
New matches between the first and the last key-frames tie them together:

1. SIFT descriptors (Lowe, IJCV 2004) computed *at the tracked points* of each frame (upright, one
   fixed size), matched with Lowe's ratio test and the mutual-best check;
2. each match refined to sub-pixel by pyramidal Lucas–Kanade from the other frame's point, with a
   forward–backward check (Kalal et al., ICPR 2010);
3. the pairs verified by a fundamental matrix in RANSAC.

The descriptors at the tracked points are computed once per end key-frame, and the end key-frames'
SIFT features come from the caller's :class:`~worker.pipeline.sfm.matching.SiftCache` when given.
The descriptions and then the pairs run on the matching's worker threads (OpenCV releases the GIL;
each task has its own SIFT object, the results are gathered in order: the same as one thread).

A verified match of track ``t`` (frame ``a``) to frame ``b`` becomes a new observation of ``t`` in
``b`` (and the other way round), so the points of the start are seen again at the end and the
global bundle adjustment closes the loop.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from worker.pipeline.sfm.matching import SiftCache, mutual_matches, sift_tracks
from worker.pipeline.sfm.tracks import TrackTable
from worker.pipeline.threadpool import thread_map
from worker.pipeline.track import fit_fundamental

ImageFn = Callable[[int], NDArray[np.uint8]]
"""Grey (H, W) uint8 image of a frame index."""


@dataclass(frozen=True)
class LoopOptions:
    """Loop-closure matching."""

    ends: int = 3
    """Key-frames at each end of the sequence that are matched against each other."""
    min_matches: int = 15
    """Verified matches for an image pair to count as a loop link."""
    ratio: float = 0.85
    """Lowe's ratio for the descriptor matching."""
    descriptor_size_px: float = 12.0
    """Size of the SIFT descriptor window at each tracked point (px)."""
    fb_max_px: float = 0.7
    """Forward–backward limit of the Lucas–Kanade refinement (px)."""
    ransac_px: float = 1.5
    """Fundamental-matrix inlier threshold (px)."""
    win_size: int = 21
    """Lucas–Kanade window (px)."""
    max_features: int = 3000
    """Strongest SIFT keypoints per image in the matching of the end key-frames."""


@dataclass
class LoopResult:
    """Observations the loop closure adds."""

    table: TrackTable
    """The track table with the new observations."""
    links: list[tuple[int, int, int]] = field(default_factory=list)
    """(first-side frame, last-side frame, verified matches) of each accepted pair."""
    added: int = 0
    """Observations added."""


def _describe(image: NDArray[np.uint8], xy: NDArray[np.float64], size: float, sift: cv2.SIFT) -> NDArray[np.float32]:
    kps = [cv2.KeyPoint(float(x), float(y), size, 0.0) for x, y in xy]
    kept, desc = sift.compute(image, kps)
    if desc is None or len(kept) != len(kps):  # compute() drops points too close to the border
        out = np.full((len(kps), 128), 1e6, np.float32)
        if desc is not None:
            index = {(round(k.pt[0], 3), round(k.pt[1], 3)): i for i, k in enumerate(kept)}
            for i, (x, y) in enumerate(xy):
                j = index.get((round(float(x), 3), round(float(y), 3)))
                if j is not None:
                    out[i] = desc[j]
        return out
    return np.asarray(desc, np.float32)


def _lk(a: NDArray[np.uint8], b: NDArray[np.uint8], p: NDArray[np.float64], guess: NDArray[np.float64], win: int):
    q, st, _ = cv2.calcOpticalFlowPyrLK(
        a,
        b,
        p.astype(np.float32).reshape(-1, 1, 2),
        guess.astype(np.float32).reshape(-1, 1, 2).copy(),
        winSize=(win, win),
        maxLevel=2,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 0.01),
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    return np.asarray(q, np.float64).reshape(-1, 2), np.asarray(st).reshape(-1).astype(bool)


_Matched = tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]
"""(K,) track ids in ``a``, (K,) track ids in ``b``, (K, 2) their refined positions in ``b`` and in ``a``."""


def match_frames(
    table: TrackTable,
    image: ImageFn,
    a: int,
    b: int,
    opts: LoopOptions,
    sift: cv2.SIFT,
    described: dict[int, NDArray[np.float32]] | None = None,
) -> _Matched:
    """Verified matches between the tracked points of frames ``a`` and ``b``: (K,) track ids in
    ``a``, (K,) track ids in ``b``, (K, 2) refined positions of the ``a`` tracks in ``b`` and (K, 2)
    of the ``b`` tracks in ``a``. ``described``: a cache of each frame's (K, 128) float32
    descriptors at its tracked points (filled as frames are described)."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)))
    oa, ob = table.frame_obs(a), table.frame_obs(b)
    if len(oa) < opts.min_matches or len(ob) < opts.min_matches:
        return empty
    ia, ib = image(a), image(b)
    xa, xb = table.xy[oa], table.xy[ob]
    cache = {} if described is None else described
    for f, img, xf in ((a, ia, xa), (b, ib, xb)):
        if f not in cache:
            cache[f] = _describe(img, xf, opts.descriptor_size_px, sift)
    da, db = cache[a], cache[b]
    pairs, _ = mutual_matches(da, db, opts.ratio)
    if len(pairs) < opts.min_matches:
        return empty
    pa, pb = xa[pairs[:, 0]], xb[pairs[:, 1]]
    # refine: a's point into b, starting at b's matched point, and back
    qb, ok1 = _lk(ia, ib, pa, pb, opts.win_size)
    back, ok2 = _lk(ib, ia, qb, pa, opts.win_size)
    qa, ok3 = _lk(ib, ia, pb, pa, opts.win_size)
    back2, ok4 = _lk(ia, ib, qa, pb, opts.win_size)
    good = ok1 & ok2 & ok3 & ok4
    good &= np.linalg.norm(back - pa, axis=1) < opts.fb_max_px
    good &= np.linalg.norm(back2 - pb, axis=1) < opts.fb_max_px
    if good.sum() < opts.min_matches:
        return empty
    fit = fit_fundamental(pa[good].astype(np.float32), qb[good].astype(np.float32), opts.ransac_px)
    if fit is None:
        return empty
    sel = np.flatnonzero(good)[fit[1]]
    if len(sel) < opts.min_matches:
        return empty
    return table.track[oa[pairs[sel, 0]]], table.track[ob[pairs[sel, 1]]], qb[sel], qa[sel]


def close_loop(
    table: TrackTable,
    image: ImageFn,
    keyframes: Sequence[int],
    opts: LoopOptions = LoopOptions(),
    cache: SiftCache | None = None,
) -> LoopResult:
    """Match the first ``opts.ends`` key-frames against the last ones (pairs that already share
    tracks are skipped) and add the verified matches as observations (see the module docstring).
    ``cache``: SIFT features to reuse for the end key-frames (its reader must be ``image``'s)."""
    kf = list(keyframes)
    n = min(opts.ends, len(kf) // 3)
    out = LoopResult(table)
    if n < 1:
        return out
    tracks: list[NDArray[np.int64]] = []
    frames: list[NDArray[np.int64]] = []
    xys: list[NDArray[np.float64]] = []
    todo = [(a, b) for a in kf[:n] for b in kf[-n:] if table.n_shared(a, b) < opts.min_matches]
    # the descriptors at the tracked points of every frame a pair will describe, then the pairs,
    # each on the worker threads (OpenCV releases the GIL; results in order: the same as serial)
    enough = {f for ab in todo for f in ab if len(table.frame_obs(f)) >= opts.min_matches}
    need = sorted({f for ab in todo if set(ab) <= enough for f in ab})
    grays = {f: image(f) for f in need}

    def describe(f: int) -> NDArray[np.float32]:
        return _describe(grays[f], table.xy[table.frame_obs(f)], opts.descriptor_size_px, cv2.SIFT.create())

    described = dict(zip(need, thread_map(describe, need), strict=True))

    def match(ab: tuple[int, int]) -> _Matched:
        return match_frames(table, image, ab[0], ab[1], opts, cv2.SIFT.create(), dict(described))

    for (a, b), (ta, tb, qb, qa) in zip(todo, thread_map(match, todo), strict=True):
        if len(ta) == 0:
            continue
        out.links.append((int(a), int(b), len(ta)))
        tracks += [ta, tb]
        frames += [np.full(len(ta), b, np.int64), np.full(len(tb), a, np.int64)]
        xys += [qb, qa]
    before = table.n_obs
    if tracks:
        table = table.with_observations(np.concatenate(tracks), np.concatenate(frames), np.concatenate(xys))
    # SIFT keypoints matched among the end key-frames, kept where a track spans both ends
    ends = kf[:n] + kf[-n:]
    pairs = [(a, b) for i, a in enumerate(ends) for b in ends[i + 1 :]]
    features = cache if cache is not None else SiftCache(image)
    new = sift_tracks(features, ends, pairs, ratio=0.8, ransac_px=opts.ransac_px, max_features=opts.max_features)
    if len(new.track):
        first = np.isin(new.frame, kf[:n])
        both = (np.bincount(new.track, weights=first, minlength=new.track.max() + 1) > 0) & (
            np.bincount(new.track, weights=~first, minlength=new.track.max() + 1) > 0
        )
        new = new.keep_tracks(both)
        for (a, b), k in new.pairs.items():
            if (a in kf[:n]) != (b in kf[:n]):
                out.links.append((int(a), int(b), -k))
        table = table.extended(new.frame, new.xy, new.track)
    out.table = table
    out.added = table.n_obs - before
    return out


def frame_reader(paths: Sequence[Path]) -> ImageFn:
    """An :data:`ImageFn` reading (and caching) the grey frames at ``paths``."""
    from worker.pipeline.track import read_gray

    cache: dict[int, NDArray[np.uint8]] = {}

    def image(f: int) -> NDArray[np.uint8]:
        if f not in cache:
            cache[f] = read_gray(paths[f])
        return cache[f]

    return image
