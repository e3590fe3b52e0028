"""Simulated digital lines: a DigitalOut that records every edge with its times, and a settable DigitalIn.

The output keeps both the engine time each edge was given (t_s) and the perf_counter time at which the line actually
changed (perf_s), so the pulse a laser trigger produced can be measured as it would be on an oscilloscope.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass


class SimDaqWriteError(RuntimeError):
    """A simulated DAQ write failure, injected through SimDigitalOut.fail_after_writes."""


@dataclass(frozen=True)
class Edge:
    """One change of a digital line."""

    level: bool
    t_s: float
    perf_s: float


class SimDigitalOut:
    """A digital output line that records its edges (a DigitalOut).

    fail_after_writes > 0 makes that many next writes change the line and then raise, the worst case of a real card:
    the level was applied but the driver reported an error, so the caller cannot know the line's state.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._level = False
        self._edges: list[Edge] = []
        self.fail_after_writes = 0

    @property
    def level(self) -> bool:
        with self._lock:
            return self._level

    @property
    def edges(self) -> list[Edge]:
        with self._lock:
            return list(self._edges)

    def set_line(self, value: bool, t_s: float) -> None:
        with self._lock:
            value = bool(value)
            if value != self._level:
                self._edges.append(Edge(value, t_s, time.perf_counter()))
                self._level = value
            if self.fail_after_writes > 0:
                self.fail_after_writes -= 1
                raise SimDaqWriteError(f"simulated DAQ write error after driving the line {'high' if value else 'low'}")

    def high_intervals_s(self) -> list[float]:
        """How long the line stayed high each time it went high and came back low (perf_counter seconds)."""
        edges = self.edges
        return [fall.perf_s - rise.perf_s for rise, fall in zip(edges, edges[1:]) if rise.level and not fall.level]


class SimDigitalIn:
    """A digital input line whose level a test or the simulated instrument sets (a DigitalIn)."""

    def __init__(self, level: bool = True) -> None:
        self.level = level

    def read(self) -> bool:
        return self.level
