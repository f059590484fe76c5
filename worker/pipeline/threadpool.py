"""Independent GIL-releasing work (OpenCV calls, large NumPy array operations) on worker threads.

The calibration's SIFT detections and pair matches, the free-space carving's plane sweeps and the
refinement's patch scores are independent per item and spend their time in OpenCV and in NumPy
loops over large arrays, which release the GIL; :func:`thread_map` runs them on :data:`THREADS`
threads and returns the results in input order, so the answer is ``[fn(x) for x in items]`` —
every item's computation is deterministic and independent of the others. (The bundle
adjustments are NumPy on small arrays that hold the GIL: they fork processes instead,
``sfm/parallel.py``.)"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

from worker.pipeline.sfm.parallel import cores

_T = TypeVar("_T")
_R = TypeVar("_R")


THREADS = max(1, min(4, cores()))
"""Worker threads of :func:`thread_map`: the usable cores, at most 4 (each in-flight item holds
its own images and score arrays); 1 runs everything inline."""


def thread_map(fn: Callable[[_T], _R], items: Iterable[_T], threads: int | None = None) -> list[_R]:
    """``[fn(x) for x in items]``, on ``threads`` (default :data:`THREADS`) worker threads when
    there is more than one item."""
    threads = THREADS if threads is None else threads
    work = list(items)
    if threads <= 1 or len(work) < 2:
        return [fn(x) for x in work]
    with ThreadPoolExecutor(max_workers=min(threads, len(work))) as pool:
        return list(pool.map(fn, work))
