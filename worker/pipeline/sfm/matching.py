"""New tracks from SIFT matches between chosen pairs of frames (for loop closure and for photo
sets whose tracks do not chain), with the track stage's own SIFT machinery: Lowe's ratio test and
mutual best matches verified by a RANSAC fundamental matrix (as ``track.match_pair``), linked by
union-find (``track.link_tracks``), chains that break a matched pair's epipolar geometry dropped
(``track.inconsistent_labels``).

The nearest neighbours are found exactly, by brute force, but as one BLAS product per pair:
``|a − b|² = |a|² + |b|² − 2 a·b`` gives both directions' two nearest neighbours (the forward and
the backward ratio test) from one (N1, N2) distance matrix, about five times faster than two
``cv2.BFMatcher.knnMatch`` calls. The SIFT features of each frame are computed once
(:class:`SiftCache`) and shared by every pair and every caller that asks for the same number.

The detections and the pairs run on worker threads (:mod:`worker.pipeline.threadpool`): OpenCV's
SIFT and RANSAC and the BLAS product release the GIL, every task has its own SIFT object and
counts, and the results are gathered in input order, so the matches are the same as one thread's."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, fields

import cv2
import numpy as np
from numpy.typing import NDArray

from worker.pipeline import threadpool
from worker.pipeline.sfm.parallel import in_forked_child
from worker.pipeline.threadpool import thread_map
from worker.pipeline.track import (
    MIN_RANSAC_POINTS,
    SIFT_MAX_FEATURES,
    Features,
    PairMatch,
    PairMatches,
    SiftCounts,
    fit_fundamental,
    inconsistent_labels,
    link_tracks,
    sift_features,
)

ImageFn = Callable[[int], NDArray[np.uint8]]
"""Grey (H, W) uint8 image of a frame index."""

CONTRAST_THRESHOLD = 0.01
"""SIFT's contrast threshold on the equalised images (OpenCV's default is 0.04)."""
CLAHE_CLIP = 3.0
"""Clip limit of the local histogram equalisation before SIFT."""
_ROW_BLOCK = 2048
"""Rows of the distance matrix computed at once (bounds its memory to ``_ROW_BLOCK × N2`` floats)."""


def _two_best(
    s: NDArray[np.float32], a: NDArray[np.float32], b: NDArray[np.float32]
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Per row of the (n, N2) scores ``s = a·b − |b|²/2`` (overwritten): the best column and the
    (n, 2) float64 squared distances from the rows of ``a`` (n, D) to the best and the second best
    rows of ``b`` (N2, D), recomputed directly (``inf`` without a second)."""
    rows = np.arange(len(s))
    j1 = np.argmax(s, axis=1)
    dist = np.full((len(s), 2), np.inf)
    # the distances again, directly and in float64 (the expansion loses digits to |a|²)
    dist[:, 0] = _sq_dist(a, b[j1])
    if s.shape[1] > 1:
        s[rows, j1] = -np.inf
        dist[:, 1] = _sq_dist(a, b[np.argmax(s, axis=1)])
    return j1.astype(np.int64), dist


def nearest_two(a: NDArray[np.float32], b: NDArray[np.float32]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Exact two nearest neighbours in ``b`` (N2, D) of each row of ``a`` (N1, D) under the L2 norm:
    (N1,) int64 index of the nearest and (N1, 2) float64 squared distances to the nearest and the
    second nearest (``inf`` when ``b`` has one row). Brute force as a BLAS product
    (``argmin_j |a_i − b_j|² = argmax_j (a_i·b_j − |b_j|²/2)``), in blocks of rows."""
    a = np.ascontiguousarray(a, dtype=np.float32)
    b = np.ascontiguousarray(b, dtype=np.float32)
    half_n2 = 0.5 * np.einsum("ij,ij->i", b, b, dtype=np.float64).astype(np.float32)
    best = np.zeros(len(a), np.int64)
    dist = np.full((len(a), 2), np.inf)
    if len(b) == 0:
        return best, dist
    for lo in range(0, len(a), _ROW_BLOCK):
        hi = min(lo + _ROW_BLOCK, len(a))
        s = a[lo:hi] @ b.T  # (n, N2) a·b
        s -= half_n2[None, :]
        best[lo:hi], dist[lo:hi] = _two_best(s, a[lo:hi], b)
    return best, dist


def _sq_dist(a: NDArray[np.float32], b: NDArray[np.float32]) -> NDArray[np.float64]:
    """(N,) float64 squared distances between the rows of (N, D) ``a`` and (N, D) ``b``."""
    d = a.astype(np.float64) - b
    return np.einsum("ij,ij->i", d, d)


def ratio_test(a: NDArray[np.float32], b: NDArray[np.float32], ratio: float) -> NDArray[np.int64]:
    """(N1,) index into ``b`` of each ``a`` descriptor's nearest neighbour when it passes Lowe's
    ratio test (nearest < ``ratio`` × second nearest distance), −1 where it does not or where ``b``
    has fewer than two rows (the same answer as ``track.ratio_matches``, without OpenCV's matcher)."""
    out = np.full(len(a), -1, np.int64)
    if len(a) == 0 or len(b) < 2:
        return out
    best, dist = nearest_two(a, b)
    ok = dist[:, 0] < ratio * ratio * dist[:, 1]
    out[ok] = best[ok]
    return out


def mutual_matches(a: NDArray[np.float32], b: NDArray[np.float32], ratio: float) -> tuple[NDArray[np.int64], int]:
    """(K, 2) int64 index pairs ``(i in a, j in b)`` that pass the ratio test both ways and are each
    other's nearest neighbours (ordered by ``i``, as ``track.mutual``), and the number of forward
    ratio-test matches."""
    fwd = ratio_test(a, b, ratio)
    i1 = np.flatnonzero(fwd >= 0)
    # the backward test only matters for the descriptors of b that some forward match points at
    targets = np.unique(fwd[i1])
    bwd = np.full(len(b), -1, np.int64)
    bwd[targets] = ratio_test(np.asarray(b)[targets], a, ratio)
    i1 = i1[bwd[fwd[i1]] == i1]
    return np.stack([i1, fwd[i1]], axis=1).astype(np.int64), int((fwd >= 0).sum())


def verified_matches(
    f1: Features, f2: Features, ratio: float, ransac_px: float, counts: SiftCounts
) -> PairMatch | None:
    """Mutual ratio-test matches between two images that are inliers of a RANSAC fundamental matrix
    (``track.match_pair`` with :func:`mutual_matches`); ``None`` when fewer than
    ``MIN_RANSAC_POINTS`` survive."""
    pairs, n_fwd = mutual_matches(f1.desc, f2.desc, ratio)
    counts.mutual += n_fwd - len(pairs)
    fit = fit_fundamental(f1.xy[pairs[:, 0]], f2.xy[pairs[:, 1]], ransac_px)
    if fit is None or int(fit[1].sum()) < MIN_RANSAC_POINTS:
        counts.pairs_dropped += 1
        return None
    counts.ransac += int((~fit[1]).sum())
    return PairMatch(pairs=pairs[fit[1]], F=fit[0])


class SiftCache:
    """SIFT keypoints and descriptors (Lowe 2004) of frames, each computed once per keypoint budget:
    on the grey image, locally equalised first with ``equalise`` (CLAHE, Zuiderveld 1994), with
    SIFT's ``contrast_threshold`` and ``nfeatures`` = the budget. (The strongest ``n`` of a larger
    detection are the same keypoints, but SIFT returns them in another order, and the order steers
    the RANSAC sampling of the pair's verification: a detection per budget keeps the matches
    exactly as they were. The calibrate stage now gives the loop closure the key-frames' budget, so
    the end key-frames are detected once: ``CalibrateConfig.loop_shares_keyframe_features``.)"""

    def __init__(self, image: ImageFn, contrast_threshold: float = CONTRAST_THRESHOLD, equalise: bool = True):
        self.image = image
        self.contrast_threshold = contrast_threshold
        self.equalise = equalise
        self._store: dict[tuple[int, int], Features] = {}
        self._gray: dict[int, NDArray[np.uint8]] = {}

    @property
    def computed(self) -> int:
        """Detections run so far."""
        return len(self._store)

    def _read(self, frame: int) -> NDArray[np.uint8]:
        """(H, W) uint8 grey image of ``frame``, equalised by CLAHE when ``equalise`` (a CLAHE
        object per call, which keeps buffers: safe on a worker thread); the cached one if read."""
        gray = self._gray.get(frame)
        if gray is None:
            gray = self.image(frame)
            if self.equalise:
                clahe = cv2.createCLAHE(clipLimit=CLAHE_CLIP, tileGridSize=(8, 8))
                gray = np.asarray(clahe.apply(gray), np.uint8)
        return gray

    def _equalised(self, frame: int) -> NDArray[np.uint8]:
        """:meth:`_read`, kept for the next caller."""
        return self._gray.setdefault(frame, self._read(frame))

    def _detect(self, gray: NDArray[np.uint8], max_features: int) -> Features:
        """One detection (a SIFT object of its own: safe on a worker thread)."""
        sift = cv2.SIFT.create(nfeatures=max_features, contrastThreshold=self.contrast_threshold)
        return sift_features(gray, sift)

    def features(self, frame: int, max_features: int) -> Features:
        """The strongest ``max_features`` SIFT features of ``frame`` ((N, 2) float32 xy, (N, 128)
        float32 descriptors)."""
        key = (int(frame), int(max_features))
        if key not in self._store:
            self._store[key] = self._detect(self._equalised(key[0]), key[1])
        return self._store[key]

    def prefetch(self, frames: Sequence[int], max_features: int, threads: int | None = None) -> None:
        """Detect the features of ``frames`` not computed yet, on ``threads`` (default
        :data:`~worker.pipeline.threadpool.THREADS`) worker threads (each frame read and equalised
        on its task's thread too)."""
        n = int(max_features)
        todo = [f for f in dict.fromkeys(int(f) for f in frames) if (f, n) not in self._store]

        def task(f: int) -> tuple[NDArray[np.uint8], Features]:
            gray = self._read(f)
            return gray, self._detect(gray, n)

        pooled = len(todo) > 1 and (threadpool.THREADS if threads is None else threads) > 1
        with opencv_single_threaded(pooled):
            found = thread_map(task, todo, threads)
        for f, (gray, feat) in zip(todo, found, strict=True):
            self._gray.setdefault(f, gray)
            self._store[(f, n)] = feat


@contextmanager
def opencv_single_threaded(active: bool = True) -> Iterator[None]:
    """OpenCV's own worker threads off while the block runs (when ``active``) and restored after:
    the SIFT detections already fill the cores from the worker threads, and inside each one
    OpenCV's threads only add switching (templeRing's 27 key-frames: 3.79 → 3.58 CPU-s, 1.92 →
    1.87 s on two threads). SIFT finds the same keypoints in the same order with any thread count.
    Never in a child forked by ``sfm/parallel.py``
    (:func:`~worker.pipeline.sfm.parallel.in_forked_child`)."""
    if not active or in_forked_child():
        yield
        return
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


@dataclass(frozen=True)
class NewTracks:
    """Tracks made from matches: observation ``k`` of local track ``track[k]`` is in ``frame[k]`` at ``xy[k]``."""

    track: NDArray[np.int64]
    """(N,) int64 local track ids ``0 … n-1``."""
    frame: NDArray[np.int64]
    """(N,) int64 frame indices."""
    xy: NDArray[np.float64]
    """(N, 2) float64 pixel positions."""
    pairs: dict[tuple[int, int], int]
    """Verified matches of each frame pair that had enough."""

    def keep_tracks(self, keep: NDArray[np.bool_]) -> NewTracks:
        """Only the tracks whose local id is set in the (n,) mask ``keep``, renumbered."""
        sel = keep[self.track]
        _, ids = np.unique(self.track[sel], return_inverse=True)
        return NewTracks(ids.astype(np.int64), self.frame[sel], self.xy[sel], self.pairs)


_Tried = tuple[PairMatch | None, SiftCounts]


def _match_rows(
    match: Callable[[tuple[int, int]], _Tried], rows: Sequence[tuple[int, tuple[int, int]]], stop_at_failure: bool
) -> dict[tuple[int, int], _Tried]:
    """``match`` of every index pair of ``rows`` ((row key, pair) in order) on the worker threads;
    with ``stop_at_failure``, round ``k`` matches the ``k``-th pair of each row whose earlier pairs
    all verified (a row stops at its first failure)."""
    if not stop_at_failure:
        pairs = list(dict.fromkeys(ij for _, ij in rows))
        return dict(zip(pairs, thread_map(match, pairs), strict=True))
    by_row: dict[int, list[tuple[int, int]]] = {}
    for key, ij in rows:
        if ij not in by_row.setdefault(key, []):
            by_row[key].append(ij)
    out: dict[tuple[int, int], _Tried] = {}
    alive = set(by_row)
    for k in range(max((len(v) for v in by_row.values()), default=0)):
        todo = [(key, by_row[key][k]) for key in by_row if key in alive and len(by_row[key]) > k]
        todo = [(key, ij) for key, ij in todo if ij not in out]
        for (key, ij), result in zip(todo, thread_map(match, [ij for _, ij in todo]), strict=True):
            out[ij] = result
            if result[0] is None:
                alive.discard(key)
    return out


def sift_tracks(
    image: ImageFn | SiftCache,
    frames: Sequence[int],
    pairs: Sequence[tuple[int, int]],
    ratio: float = 0.8,
    ransac_px: float = 1.0,
    contrast_threshold: float = CONTRAST_THRESHOLD,
    equalise: bool = True,
    max_features: int = SIFT_MAX_FEATURES,
    stop_at_failure: bool = False,
) -> NewTracks:
    """SIFT tracks over ``frames`` from the matches of ``pairs`` (frame indices, both in ``frames``).

    ``image``: a frame reader, or a :class:`SiftCache` whose features are reused (then
    ``contrast_threshold`` and ``equalise`` are the cache's). With ``equalise`` the grey images are
    first equalised locally (CLAHE, Zuiderveld 1994) and ``contrast_threshold`` (SIFT's, OpenCV
    default 0.04) is lowered: dark, matte, low-texture objects (the Middlebury dino: ~150 keypoints
    an image with the defaults, ~1,200 this way) then get enough keypoints for views ~23° apart to
    match. ``max_features``: the strongest keypoints kept per image (matching costs grow with its
    square).

    ``stop_at_failure``: the pairs that share their first frame are tried in their order in
    ``pairs``, and those after the first that fails verification are skipped (a key-frame with its
    next ones, widening baselines: templeRing, dinoRing and synthetic_stele verify no pair after a
    failed one, and skip 15, 30 and 18 pairs of 120, 185 and 200)."""
    frames = [int(f) for f in frames]
    pos = {f: i for i, f in enumerate(frames)}
    cache = image if isinstance(image, SiftCache) else SiftCache(image, contrast_threshold, equalise)
    cache.prefetch(frames, max_features)
    features: list[Features] = [cache.features(f, max_features) for f in frames]
    index_pairs = [(int(a), int(b)) for a, b in (sorted((pos[a], pos[b])) for a, b in pairs)]

    def match(ij: tuple[int, int]) -> tuple[PairMatch | None, SiftCounts]:
        own = SiftCounts()
        return verified_matches(features[ij[0]], features[ij[1]], ratio, ransac_px, own), own

    counts = SiftCounts()
    matches: PairMatches = {}
    tried = _match_rows(
        match, [(int(pos[a]), ij) for (a, _), ij in zip(pairs, index_pairs, strict=True)], stop_at_failure
    )
    for ij in index_pairs:
        if ij not in tried:
            continue
        m, own = tried[ij]
        for name in (f.name for f in fields(SiftCounts)):
            setattr(counts, name, getattr(counts, name) + getattr(own, name))
        if m is not None:
            matches[ij] = m
    empty = NewTracks(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), {})
    if not matches:
        return empty
    linked = link_tracks(features, matches, counts)
    bad = inconsistent_labels(features, linked, matches, ransac_px)
    linked = linked.subset(~np.isin(linked.label, bad))
    if len(linked.label) == 0:
        return empty
    _, track = np.unique(linked.label, return_inverse=True)
    xy = np.array([features[i].xy[k] for i, k in zip(linked.image.tolist(), linked.kp.tolist(), strict=True)])
    frame = np.asarray(frames, dtype=np.int64)[linked.image]
    verified = {(frames[i], frames[j]): len(m.pairs) for (i, j), m in matches.items()}
    lengths = np.bincount(track)
    keep = lengths[track] >= 2
    out = NewTracks(track.astype(np.int64)[keep], frame[keep], xy.reshape(-1, 2).astype(np.float64)[keep], verified)
    return out.keep_tracks(np.bincount(out.track, minlength=int(track.max()) + 1) >= 2) if len(out.track) else empty
