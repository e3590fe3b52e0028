"""Injected time.

Every time-dependent part of endoscan takes a Clock. RealClock runs the instrument live; VirtualClock makes the
whole instrument deterministic and faster than real time, so tests run long scans in short time.
"""

from __future__ import annotations

import asyncio
import time
from typing import Protocol


class Clock(Protocol):
    def now_s(self) -> float:
        """Seconds since the clock's epoch (monotonic)."""
        ...

    async def sleep_until(self, t_s: float) -> None:
        """Return once now_s() >= t_s."""
        ...


class RealClock:
    """Monotonic wall time. sleep_until sleeps coarsely, then spins the last fraction for sub-ms deadlines."""

    def __init__(self, spin_s: float = 0.0003, epoch_perf_s: float | None = None) -> None:
        """epoch_perf_s: another RealClock's epoch_perf_s, to keep its time in this process."""
        self._t0 = time.perf_counter() if epoch_perf_s is None else epoch_perf_s
        self._spin_s = spin_s

    def now_s(self) -> float:
        return time.perf_counter() - self._t0

    @property
    def epoch_perf_s(self) -> float:
        """time.perf_counter() at this clock's zero: the monotonic clock is system-wide, so another process (the
        simulated hardware) can keep the same time."""
        return self._t0

    async def sleep_until(self, t_s: float) -> None:
        remaining = t_s - self.now_s()
        if remaining > self._spin_s:
            await asyncio.sleep(remaining - self._spin_s)
        while self.now_s() < t_s:
            await asyncio.sleep(0)

    def sleep_until_blocking(self, t_s: float) -> None:
        """Thread-side variant for loops that run off the event loop."""
        remaining = t_s - self.now_s()
        if remaining > self._spin_s:
            time.sleep(remaining - self._spin_s)
        while self.now_s() < t_s:
            pass


class VirtualClock:
    """Time that only moves when told to: advance() or sleep_until() jump straight to the deadline."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t_s = start_s

    def now_s(self) -> float:
        return self._t_s

    def advance(self, dt_s: float) -> None:
        if dt_s < 0:
            raise ValueError("a virtual clock cannot go backwards")
        self._t_s += dt_s

    def advance_to(self, t_s: float) -> None:
        if t_s > self._t_s:
            self._t_s = t_s

    async def sleep_until(self, t_s: float) -> None:
        self.advance_to(t_s)
        await asyncio.sleep(0)

    def sleep_until_blocking(self, t_s: float) -> None:
        self.advance_to(t_s)
