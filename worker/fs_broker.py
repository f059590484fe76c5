"""The embedded broker: kombu's filesystem transport with each message written whole.

kombu's ``filesystem`` channel creates a message's file in the queue folder and then writes it;
a consumer polling the folder can move and read the file in between, get an empty payload and
stop with an unrecoverable ``JSONDecodeError`` (seen once in a test whose job was posted as the
worker started polling: the worker died, the job stayed queued). Here a message is written under
a name the consumers skip (``….msg.part``: not their queue's ``<queue>.msg`` suffix) and renamed
into place, which POSIX makes atomic within the folder (a producer killed mid-write leaves a
``.part`` file that nothing reads). Registered for ``filesystem://`` URLs by
:func:`register` (kombu's transport alias table), in the API's and the worker's processes alike.
"""

from __future__ import annotations

import os
import uuid
from time import monotonic
from typing import Any

from kombu.exceptions import ChannelError
from kombu.transport import TRANSPORT_ALIASES, filesystem
from kombu.utils.encoding import str_to_bytes
from kombu.utils.json import dumps

PART_SUFFIX = ".part"
"""Suffix of a message still being written."""


class Channel(filesystem.Channel):
    """kombu's filesystem channel whose messages appear in the queue folder only when complete."""

    def _put(self, queue: Any, payload: Any, **kwargs: Any) -> None:  # type: ignore[override]
        """Put ``payload`` onto ``queue``: written to ``<name>.part``, then renamed to ``<name>``
        (kombu's own name: milliseconds, a UUID and the queue, so the order is kept)."""
        name = f"{round(monotonic() * 1000)}_{uuid.uuid4()}.{queue}.msg"
        final = os.path.join(self.data_folder_out, name)
        partial = final + PART_SUFFIX
        try:
            with open(partial, "wb") as fh:
                fh.write(str_to_bytes(dumps(payload)))
            os.replace(partial, final)
        except OSError as exc:
            raise ChannelError(f"Cannot add file {final!r} to directory") from exc


class Transport(filesystem.Transport):
    """kombu's filesystem transport with :class:`Channel`."""

    Channel = Channel


def register() -> None:
    """Make ``filesystem://`` broker URLs use :class:`Transport` in this process."""
    TRANSPORT_ALIASES["filesystem"] = f"{__name__}:Transport"
