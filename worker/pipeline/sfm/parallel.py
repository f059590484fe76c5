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
deterministic and independent of the others. A failed child's traceback is logged. A child dies
with this process (Linux's ``PR_SET_PDEATHSIG``: a hard time limit or the OOM killer leave no
orphan computing on), and when this process leaves the map by an exception (its own share's, or
a soft time limit raised while it waits) it kills and reaps the children and removes their files.

The CPU time of the children is not in :func:`time.process_time` of this process; it is in
:func:`children_cpu_s` once they have been waited for."""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import pickle
import resource
import signal
import tempfile
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

_T = TypeVar("_T")
_R = TypeVar("_R")

log = logging.getLogger(__name__)
_PR_SET_PDEATHSIG = 1


_forked_child = False
"""Set in a child forked by :func:`fork_map`."""


def in_forked_child() -> bool:
    """Whether this process is a child forked by :func:`fork_map` (where OpenCV's thread count
    must stay as it is: ``cv2.setNumThreads`` waits there forever for the parent's pool threads)."""
    return _forked_child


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


def cores() -> int:
    """CPUs this process may run on (its affinity mask where the platform has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _die_with_parent(parent: int) -> None:
    """Linux: the kernel kills this child when the parent dies (a hard time limit, the OOM
    killer), so no orphan computes on for a task that is gone; leave at once if it already has."""
    with contextlib.suppress(OSError, AttributeError):  # not Linux: no such call
        ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:
        os._exit(4)


def _child(fn: Callable[[_T], _R], items: Sequence[_T], share: list[int], fd: int, parent: int) -> None:
    """Body of a forked child: its share's results (or the error's traceback) pickled into the
    open temporary file ``fd``; never returns."""
    global _forked_child
    _forked_child = True
    code = 0
    try:
        _die_with_parent(parent)
        try:
            payload: tuple[str, object] = ("ok", [fn(items[i]) for i in share])
        except BaseException:  # reported back; the parent runs the share itself
            payload, code = ("error", traceback.format_exc()), 1
        with os.fdopen(fd, "wb") as fh:
            pickle.dump(payload, fh, protocol=pickle.HIGHEST_PROTOCOL)
    except BaseException:
        code = 2
    finally:
        os._exit(code)


@dataclass
class _Child:
    """A forked child still to be reaped, its share of the items and its results file."""

    share: list[int]
    pid: int
    path: Path


def _collect(child: _Child) -> list[object] | None:
    """Wait for ``child`` and read its results; None (and a logged reason) when it did not deliver."""
    try:
        _, status = os.waitpid(child.pid, 0)
        if os.WIFEXITED(status) and os.WEXITSTATUS(status) == 1:
            with open(child.path, "rb") as fh:
                _, error = pickle.load(fh)
            log.warning("forked share %s failed, computed again here:\n%s", child.share, error)
            return None
        if not os.WIFEXITED(status) or os.WEXITSTATUS(status) != 0:
            log.warning("forked share %s ended with status %#x, computed again here", child.share, status)
            return None
        with open(child.path, "rb") as fh:
            kind, value = pickle.load(fh)
        return value if kind == "ok" and isinstance(value, list) else None
    except (OSError, EOFError, pickle.UnpicklingError, ValueError, TypeError) as exc:
        log.warning("forked share %s delivered nothing readable (%s), computed again here", child.share, exc)
        return None
    finally:
        child.path.unlink(missing_ok=True)


def _kill(children: list[_Child]) -> None:
    """Stop and reap the children not yet collected and remove their files (this process is
    leaving the map by an exception: a cancellation, a time limit, the share's own error)."""
    for child in children:
        with contextlib.suppress(OSError):
            os.kill(child.pid, signal.SIGKILL)
            os.waitpid(child.pid, 0)
        child.path.unlink(missing_ok=True)


def fork_map(fn: Callable[[_T], _R], items: Sequence[_T], processes: int) -> list[_R]:
    """``[fn(x) for x in items]``, the items shared (:func:`shares`) between this process and up to
    ``processes − 1`` forked children (see the module docstring); serial where ``processes`` (at
    most :func:`cores`) ≤ 1, there are fewer than two items, or the platform cannot fork.
    ``fn`` must not rely on side effects: a child's changes to its copy of the data are lost.
    When this process leaves by an exception (its own share's, or one a signal raises while it
    waits), the children are killed and reaped and their files removed first."""
    work = list(items)
    processes = min(int(processes), cores())  # more processes than cores only add forks
    if processes <= 1 or len(work) < 2 or not available():
        return [fn(x) for x in work]
    parts = shares(len(work), processes)
    parent = os.getpid()
    pending: list[_Child] = []  # forked, not yet reaped
    redo: list[list[int]] = []  # shares this process computes after its own
    out: list[_R | None] = [None] * len(work)
    try:
        for share in parts[1:]:
            fd, name = tempfile.mkstemp(prefix="apadana-fork-", suffix=".pkl")
            try:
                pid = os.fork()
            except OSError:
                os.close(fd)
                Path(name).unlink(missing_ok=True)
                redo.append(share)
                continue
            if pid == 0:  # pragma: no cover - the child's coverage is not collected
                _child(fn, work, share, fd, parent)
            os.close(fd)
            pending.append(_Child(share, pid, Path(name)))
        for i in parts[0]:
            out[i] = fn(work[i])
        while pending:
            child = pending[0]
            got = _collect(child)
            pending.pop(0)
            if got is not None and len(got) == len(child.share):
                for i, v in zip(child.share, got, strict=True):
                    out[i] = v  # type: ignore[assignment]
            else:
                redo.append(child.share)
    except BaseException:
        _kill(pending)
        raise
    for share in redo:
        for i in share:
            out[i] = fn(work[i])
    return out  # type: ignore[return-value]
