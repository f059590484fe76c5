"""Independent Python-bound work of the calibration (the focal-search trials, the fragments after
the first) on several processes, with a serial fallback.

The bundle adjustments are NumPy on small arrays and hold the GIL most of the time, so threads do
not help them (two threads took 25 % more CPU for the same work); processes do. The stage runs
inside a Celery prefork worker, whose children are daemonic billiard processes: ``multiprocessing``
refuses to start children there ("daemonic processes are not allowed to have children", the check
of :meth:`multiprocessing.process.BaseProcess.start`), so this module forks itself (``os.fork``,
POSIX): each child inherits the data copy-on-write, runs its share of the items, pickles its results
into a temporary file and leaves by ``os._exit`` (no atexit handlers, no flushing of inherited
buffers); this process runs the first share meanwhile. Results come back in item order, and a share
whose child failed (a crash, a signal, an unpicklable result) is run again here, so the answer is
always ``[fn(x) for x in items]`` — the same as serial, since every item's computation is
deterministic and independent of the others.

The CPU time of the children is not in :func:`time.process_time` of this process; it is in
:func:`children_cpu_s` once they have been waited for."""

from __future__ import annotations

import os
import pickle
import resource
import tempfile
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

_T = TypeVar("_T")
_R = TypeVar("_R")


def available() -> bool:
    """Whether this platform can fork (POSIX)."""
    return hasattr(os, "fork")


def children_cpu_s() -> float:
    """CPU seconds (user + system) of this process's waited-for children so far."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return float(usage.ru_utime + usage.ru_stime)


def shares(n_items: int, processes: int) -> list[list[int]]:
    """The item indices of each process, round-robin (item ``i`` to process ``i mod processes``):
    neighbouring items of similar cost spread over the processes. Empty shares are dropped."""
    k = max(1, min(int(processes), n_items))
    return [list(range(p, n_items, k)) for p in range(k)]


def _child(fn: Callable[[_T], _R], items: Sequence[_T], share: list[int], path: Path) -> None:
    """Body of a forked child: its share's results (or the error) pickled into ``path``; never returns."""
    code = 0
    try:
        try:
            payload: tuple[str, object] = ("ok", [fn(items[i]) for i in share])
        except BaseException:  # reported back; the parent runs the share itself
            payload, code = ("error", traceback.format_exc()), 1
        with open(path, "wb") as fh:
            pickle.dump(payload, fh, protocol=pickle.HIGHEST_PROTOCOL)
    except BaseException:
        code = 2
    finally:
        os._exit(code)


def _collect(pid: int, path: Path) -> list[object] | None:
    """Wait for child ``pid`` and read its results; None when it did not deliver them."""
    try:
        _, status = os.waitpid(pid, 0)
        if not os.WIFEXITED(status) or os.WEXITSTATUS(status) != 0:
            return None
        with open(path, "rb") as fh:
            kind, value = pickle.load(fh)
        return value if kind == "ok" and isinstance(value, list) else None
    except (OSError, EOFError, pickle.UnpicklingError, ValueError, TypeError):
        return None
    finally:
        path.unlink(missing_ok=True)


def fork_map(fn: Callable[[_T], _R], items: Sequence[_T], processes: int) -> list[_R]:
    """``[fn(x) for x in items]``, the items shared (:func:`shares`) between this process and up to
    ``processes − 1`` forked children (see the module docstring); serial where ``processes`` (at
    most the machine's cores) ≤ 1, there are fewer than two items, or the platform cannot fork.
    ``fn`` must not rely on side effects: a child's changes to its copy of the data are lost."""
    work = list(items)
    processes = min(int(processes), os.cpu_count() or 1)  # more processes than cores only add forks
    if processes <= 1 or len(work) < 2 or not available():
        return [fn(x) for x in work]
    parts = shares(len(work), processes)
    children: list[tuple[list[int], int | None, Path | None]] = []  # (share, pid, results file)
    for share in parts[1:]:
        fd, name = tempfile.mkstemp(prefix="apadana-fork-", suffix=".pkl")
        os.close(fd)
        path = Path(name)
        try:
            pid = os.fork()
        except OSError:
            path.unlink(missing_ok=True)
            children.append((share, None, None))
            continue
        if pid == 0:  # pragma: no cover - the child's coverage is not collected
            _child(fn, work, share, path)
        children.append((share, pid, path))
    out: list[_R | None] = [None] * len(work)
    delivered: list[list[object] | None] = []
    try:
        for i in parts[0]:
            out[i] = fn(work[i])
    finally:  # the children are reaped (and their files removed) even when this share raises
        for _share, child, file in children:
            delivered.append(_collect(child, file) if child is not None and file is not None else None)
    for (share, _, _), got in zip(children, delivered, strict=True):
        values = got if got is not None and len(got) == len(share) else [fn(work[i]) for i in share]
        for i, v in zip(share, values, strict=True):
            out[i] = v  # type: ignore[assignment]
    return out  # type: ignore[return-value]
