"""Ending the console's worker processes (image pipeline, control loop): asked first, ended if they do not listen."""

from __future__ import annotations

import multiprocessing as mp
from multiprocessing.connection import Connection
from typing import Literal

StopMessage = tuple[Literal["stop"]]
"""What every worker's pipe accepts: stop (each worker's own messages are typed in its module)."""

_STOP_TIMEOUT_S = 5.0
_TERMINATE_TIMEOUT_S = 2.0


def stop_worker(process: mp.process.BaseProcess, connection: Connection[StopMessage, object]) -> None:
    """Send ("stop",) over the worker's pipe and wait for it to exit; terminate it if it has not within 5 s (a
    worker stuck in a long computation must not keep the console from closing)."""
    if not process.is_alive():
        return
    try:
        connection.send(("stop",))
    except (BrokenPipeError, OSError):
        pass
    process.join(timeout=_STOP_TIMEOUT_S)
    if process.is_alive():
        process.terminate()
        process.join(timeout=_TERMINATE_TIMEOUT_S)
