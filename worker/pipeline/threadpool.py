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
"""Worker threads: the CPUs this process may run on (its affinity mask, not a container's CPU
quota), at most 4 (each item in flight holds its own images and score arrays). Read at call
time, so setting it takes effect at once. With 1, :func:`thread_map` runs inline; the free-space
carving still sweeps on one worker thread beside its rendering."""


def thread_map(fn: Callable[[_T], _R], items: Iterable[_T], threads: int | None = None) -> list[_R]:
    """``[fn(x) for x in items]``, on ``threads`` (default :data:`THREADS`) worker threads when
    there is more than one item."""
    threads = THREADS if threads is None else threads
    work = list(items)
    if threads <= 1 or len(work) < 2:
        return [fn(x) for x in work]
    pool = ThreadPoolExecutor(max_workers=min(threads, len(work)))
    try:
        return list(pool.map(fn, work))
    finally:  # after a failure the items not started yet are dropped, not run
        pool.shutdown(wait=True, cancel_futures=True)
