"""Waiting in wall time for something another thread or process does, instead of sleeping a guessed while.

A test that sleeps "long enough" for a frame to cross a process boundary or a drive to answer is slow when the
guess is generous and flaky when the machine is loaded; wait_until returns as soon as the condition holds and, when it
does not within the timeout, fails naming what it waited for. Sleeps that are the test itself (time passing to show
that nothing happens, a measurement window, a client paced on purpose) stay sleeps.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

POLL_S = 0.002
"""Short beside every wait the tests make (a CAN status period is 5 ms), long enough not to starve the waited-for."""


def wait_until(condition: Callable[[], T], timeout_s: float, what: str, poll_s: float = POLL_S) -> T:
    """Poll condition() until it returns something truthy and return that; AssertionError naming `what` (and the
    last value seen) after timeout_s of wall time. The condition is tried once more at the deadline, so a slow
    poll never fails a condition that holds."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"{what}: not within {timeout_s:g} s (last seen: {value!r})")
        time.sleep(poll_s)
