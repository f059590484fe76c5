"""The Celery application. JSON only, late acks, one task at a time per worker process, and a
broker visibility timeout longer than the longest stage, so a lost worker's task is redelivered
rather than lost or duplicated mid-run."""

from __future__ import annotations

from celery import Celery

from backend.settings import Settings, get_settings
from worker import fs_broker


def broker_options(settings: Settings) -> dict[str, object]:
    """Transport options for the configured broker."""
    visibility = settings.stage_time_limit_s + 3600
    if settings.embedded_broker:
        folder = settings.broker_dir.resolve()
        for sub in ("queue", "processed", "control"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        return {
            "data_folder_in": str(folder / "queue"),
            "data_folder_out": str(folder / "queue"),
            "processed_folder": str(folder / "processed"),
            "store_processed": False,
            "control_folder": str(folder / "control"),
        }
    return {"visibility_timeout": visibility}


def make_app(settings: Settings | None = None) -> Celery:
    """Build the Celery app from the service settings."""
    settings = settings or get_settings()
    fs_broker.register()  # filesystem:// messages written whole (worker/fs_broker.py)
    app = Celery("apadana", broker=settings.broker_url, include=["worker.tasks"])
    app.conf.update(
        task_serializer="json",
        accept_content=["json"],
        result_serializer="json",
        task_ignore_result=True,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_time_limit=settings.stage_time_limit_s,
        task_soft_time_limit=settings.stage_time_limit_s - 30,
        broker_transport_options=broker_options(settings),
        broker_connection_retry_on_startup=True,
        worker_hijack_root_logger=False,
        task_default_queue="apadana",
        worker_send_task_events=False,
        worker_enable_remote_control=not settings.embedded_broker,
        # a pool process imports every stage module before it reports ready (worker.tasks)
        worker_proc_alive_timeout=60.0,
    )
    return app


app = make_app()
