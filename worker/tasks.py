"""Celery tasks: one task per stage, chained. Each takes ``(job_id, stage)``, re-reads the job from
the database, and runs the same :func:`worker.pipeline.runner.run_stage` as the CLI; a redelivered
task finds the stage's outputs and skips it, so work is never done twice."""

from __future__ import annotations

import errno
import logging
import os
import signal
import time
from pathlib import Path

from celery import chain
from celery.signals import worker_process_init

from backend import store
from backend.db import session_scope
from backend.settings import get_settings
from worker.celery_app import app
from worker.pipeline.configs import JobOptions
from worker.pipeline.registry import STAGES, stage_slice
from worker.pipeline.runner import StageError, run_stage

log = logging.getLogger(__name__)
PROGRESS_INTERVAL_S = 0.25


class Cancelled(Exception):
    """Raised inside a stage when the user cancelled the job."""


def workspace_of(job_id: str) -> Path:
    """The job's workspace folder."""
    return get_settings().jobs_dir / job_id


class _Progress:
    """Stage progress callback: writes to the database at most every PROGRESS_INTERVAL_S and
    raises :class:`Cancelled` when the job was cancelled."""

    def __init__(self, job_id: str, stage: str) -> None:
        self.job_id, self.stage, self.last = job_id, stage, 0.0

    def __call__(self, fraction: float, message: str) -> None:
        now = time.monotonic()
        if now - self.last < PROGRESS_INTERVAL_S and fraction < 1.0:
            return
        self.last = now
        if store.stage_progress(self.job_id, self.stage, fraction, message):
            raise Cancelled()


def _failpoint(stage: str) -> None:
    """Fault injection for the tests: ``APADANA_FAILPOINT=kill:<stage>`` kills this worker
    process in that stage, as the kernel's OOM killer would."""
    if get_settings().failpoint == f"kill:{stage}":
        os.kill(os.getpid(), signal.SIGKILL)


@worker_process_init.connect
def import_stage_modules(**_: object) -> None:
    """Each pool process imports every stage's module as it starts (OpenCV, SciPy, pycolmap,
    moderngl: ~1.3 s in all here), so that no job waits for them: a fresh process's first
    calibration otherwise ran ~0.3 s longer than the next ones. A module that does not import is
    logged and left to its stage, which then fails with the same error."""
    for stage in STAGES:
        try:
            stage.load()
        except Exception:
            log.exception("stage %s: its module %s does not import", stage.name, stage.target)


@app.task(name="apadana.run_stage", bind=True)
def run_stage_task(self: object, job_id: str, stage: str) -> str:
    """Run one stage of one job; returns the stage's new status."""
    try:
        if not store.stage_started(job_id, stage, get_settings().max_stage_attempts):
            return "not-run"
    except store.NotFound:
        log.warning("job %s vanished before stage %s", job_id, stage)
        return "not-run"
    with session_scope() as session:
        options = JobOptions.model_validate(store.get_job(session, job_id).options)
    _failpoint(stage)
    try:
        result = run_stage(workspace_of(job_id), stage, options, progress=_Progress(job_id, stage))
    except Cancelled:
        store.stage_cancelled(job_id)
        return "cancelled"
    except StageError as exc:
        store.stage_failed(job_id, stage, str(exc))
        raise
    except OSError as exc:
        if exc.errno != errno.ENOSPC:
            store.stage_failed(job_id, stage, f"internal error in {stage}: {type(exc).__name__}: {exc}")
            raise
        store.stage_failed(
            job_id,
            stage,
            f"the disk is full: stage {stage} could not write its outputs "
            "(the completed stages are kept; free space and rerun from this stage)",
        )
        raise StageError("disk full") from exc
    except Exception as exc:
        store.stage_failed(job_id, stage, f"internal error in {stage}: {type(exc).__name__}: {exc}")
        raise
    store.stage_finished(job_id, stage, result.report, result.skipped)
    return "skipped" if result.skipped else "succeeded"


def enqueue(job_id: str, start: str | None = None, until: str | None = None) -> str:
    """Queue the chain of stage tasks for a job; returns the chain's id."""
    stages = stage_slice(start, until)
    sig = chain(*(run_stage_task.si(job_id, s.name) for s in stages))
    return str(sig.apply_async().id)
