"""Divide: split the key-frame sequence into overlapping fragments (Sainz et al. 2003 §2.1) — at
chain breaks (too few tracks between consecutive key-frames) and by size — and calibrate each one
up to scale on its own with the incremental reconstruction."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.sfm.incremental import GrowOptions, GrowResult, grow
from worker.pipeline.sfm.parallel import fork_map
from worker.pipeline.sfm.tracks import TrackTable


def split_fragments(
    table: TrackTable, keyframes: Sequence[int], max_size: int, overlap: int, min_shared: int = 20
) -> list[list[int]]:
    """Overlapping runs of ``keyframes``: a new segment starts wherever two consecutive key-frames
    share fewer than ``min_shared`` tracks, and a segment longer than ``max_size`` is cut into
    near-equal fragments of at most ``max_size`` that share ``overlap`` key-frames with the next."""
    kf = [int(k) for k in keyframes]
    segments: list[list[int]] = [[kf[0]]] if kf else []
    for a, b in itertools.pairwise(kf):
        if table.n_shared(a, b) < min_shared:
            segments.append([b])
        else:
            segments[-1].append(b)
    out: list[list[int]] = []
    overlap = max(1, min(overlap, max_size - 2))
    for seg in segments:
        if len(seg) <= max_size:
            out.append(seg)
            continue
        step = max_size - overlap
        n = int(np.ceil((len(seg) - overlap) / step))
        size = int(np.ceil((len(seg) - overlap) / n)) + overlap  # equalised fragment size
        start = 0
        while True:
            end = min(start + size, len(seg))
            out.append(seg[start:end])
            if end == len(seg):
                break
            start = end - overlap
    return out


@dataclass
class Fragment:
    """One calibrated fragment."""

    index: int
    keyframes: list[int]
    """Key-frames the fragment was asked to calibrate."""
    result: GrowResult | None
    """The reconstruction, or ``None`` when no start pair was found."""
    focal_px: float = 0.0
    """Focal length after the fragment's adjustment."""
    notes: list[str] = field(default_factory=list)

    @property
    def registered(self) -> list[int]:
        return [] if self.result is None else list(self.result.frames)


def calibrate_fragments(
    table: TrackTable,
    fragments: Sequence[Sequence[int]],
    params: NDArray[np.float64],
    opts: GrowOptions,
    progress: Callable[[float, str], None] | None = None,
    refine_focal: bool = True,
    usable: NDArray[np.bool_] | None = None,
    processes: int = 1,
    parallel: bool = False,
) -> list[Fragment]:
    """Calibrate each fragment starting from the intrinsics ``params``; with ``refine_focal`` each
    fragment refines f in its final adjustment and the next fragment starts from the median focal
    length so far. ``usable``: observations the fragments may use (see :func:`grow`).

    ``parallel``: the first fragment alone, then the others independently (on ``processes``
    processes, ``sfm/parallel.py``), each from the first one's focal length instead of the median
    of all before it; the result does not depend on ``processes``."""
    gopts = replace(opts, refine=frozenset({"f"}) if refine_focal else frozenset())

    def run(i: int, frames: Sequence[int], focals: list[float]) -> Fragment:
        start = params.copy()
        if focals:
            start[0] = float(np.median(focals))
        res = grow(table, frames, start, gopts, usable)
        frag = Fragment(i, list(frames), res)
        if res is None:
            frag.notes.append("no pair of key-frames gave a usable relative pose")
        else:
            frag.focal_px = float(res.recon.params[0])
            if res.failed:
                frag.notes.append(f"key-frames not registered: {res.failed}")
        return frag

    def usable_focal(frag: Fragment) -> list[float]:
        return [frag.focal_px] if frag.result is not None and len(frag.result.frames) >= 3 else []

    out: list[Fragment] = []
    focals: list[float] = []
    if parallel and len(fragments) > 2:
        out.append(run(0, fragments[0], []))
        focals = usable_focal(out[0])
        if progress is not None:
            progress(1 / len(fragments), f"fragment 1/{len(fragments)}")
        rest = list(enumerate(fragments))[1:]
        out += fork_map(lambda item: run(item[0], item[1], focals), rest, processes)
        if progress is not None:
            progress(1.0, f"fragment {len(fragments)}/{len(fragments)}")
        return out
    for i, frames in enumerate(fragments):
        frag = run(i, frames, focals)
        focals += usable_focal(frag)
        out.append(frag)
        if progress is not None:
            progress((i + 1) / len(fragments), f"fragment {i + 1}/{len(fragments)}")
    return out
