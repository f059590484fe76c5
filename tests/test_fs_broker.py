"""The embedded broker (``worker/fs_broker.py``): a message is never visible half-written.

kombu's own filesystem channel creates the file in the queue folder before writing it, so a
consumer polling meanwhile can read it empty and stop with a ``JSONDecodeError``. Here a real
Celery app's connection over ``filesystem://`` puts a message, and at the moment the payload is
on disk but not yet renamed into place the consumer's ``_get`` finds nothing; after the rename it
gets the whole message."""

from __future__ import annotations

import os
from pathlib import Path
from queue import Empty
from typing import Any

import pytest

from backend.settings import Settings
from worker import fs_broker
from worker.celery_app import make_app


def test_a_message_appears_whole_or_not_at_all(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    app = make_app(Settings(data_dir=tmp_path, broker_url="filesystem://"))
    with app.connection_for_write() as conn:
        channel = conn.default_channel
        assert isinstance(channel, fs_broker.Channel), type(channel)
        seen: list[object] = []
        replace = os.replace

        def spying_replace(src: str, dst: str) -> None:
            assert Path(src).stat().st_size > 0  # written in full, not yet in place
            with pytest.raises(Empty):
                channel._get("apadana")
            seen.append(Path(dst).name)
            replace(src, dst)

        monkeypatch.setattr(fs_broker.os, "replace", spying_replace)
        payload: dict[str, Any] = {"body": "x" * 10_000, "n": 1}
        channel._put("apadana", payload)
        assert len(seen) == 1 and str(seen[0]).endswith(".apadana.msg")
        assert channel._get("apadana") == payload
        with pytest.raises(Empty):
            channel._get("apadana")
