"""CAN traffic logs (.asc or .blf, chosen by the file suffix) written by python-can's writers.

The log hangs on the master's notifier. A bus does not normally receive its own frames, so when logging, the master
opens its bus with receive_own_messages and wraps canopen's listener in ReceivedOnly: the log sees both directions
(marked Rx / Tx), while canopen still sees only what the controllers sent, exactly as without a log.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import can

#: A python-can writer class as the master uses it: called with a path, it opens the file and logs every frame.
LogWriter = Callable[[Path], can.Listener]

WRITERS: dict[str, LogWriter] = {".asc": can.ASCWriter, ".blf": can.BLFWriter}


def log_writer_for(path: Path) -> LogWriter:
    """The writer class for the file's suffix; ValueError naming the file for anything but .asc / .blf."""
    writer = WRITERS.get(path.suffix.lower())
    if writer is None:
        raise ValueError(f"CAN log {path}: the file name must end in .asc or .blf, not {path.suffix!r}")
    return writer


def open_traffic_log(path: Path) -> can.Listener:
    """A python-can writer for path (OSError if the file cannot be created)."""
    return log_writer_for(path)(path)


class ReceivedOnly(can.Listener):
    """Passes on only frames that came from the bus, not the bus's own transmissions."""

    def __init__(self, inner: can.Listener) -> None:
        self._inner = inner

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_rx:
            self._inner.on_message_received(msg)

    def stop(self) -> None:
        self._inner.stop()
