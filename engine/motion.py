"""Motion programs: what the 1 kHz control loop asks of the tip at each tick (planned setpoint, drive frame, um).

A program is a pure function of time once started, so the control loop stays trivial and deterministic: the engine
swaps programs (hold, move, scan) under a lock and the loop samples whichever is current.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from engine.trajectory import Trajectory


class MotionProgram:
    """Base: setpoint_um(t_s) for any t_s >= the program's start; done(t_s) when it has nothing left to do."""

    def setpoint_um(self, t_s: float) -> np.ndarray:
        raise NotImplementedError

    def done(self, t_s: float) -> bool:
        raise NotImplementedError


@dataclass
class Hold(MotionProgram):
    """Stay at one point (after an e-stop: where the tip was commanded when it was pressed)."""

    position_um: np.ndarray

    def setpoint_um(self, t_s: float) -> np.ndarray:
        return self.position_um

    def done(self, t_s: float) -> bool:
        return True


@dataclass
class MoveTo(MotionProgram):
    """A point-to-point move with a minimum-jerk profile: zero velocity and acceleration at both ends, so the probe
    never jerks the tissue, peak speed 1.875 x the mean, which is kept at or below speed_um_s."""

    start_um: np.ndarray
    goal_um: np.ndarray
    t_start_s: float
    speed_um_s: float
    duration_s: float = field(init=False)

    def __post_init__(self) -> None:
        self.duration_s = move_duration_s(float(np.hypot(*(self.goal_um - self.start_um))), self.speed_um_s)

    def setpoint_um(self, t_s: float) -> np.ndarray:
        tau = min(max((t_s - self.t_start_s) / self.duration_s, 0.0), 1.0)
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        return self.start_um + s * (self.goal_um - self.start_um)

    def done(self, t_s: float) -> bool:
        return t_s >= self.t_start_s + self.duration_s


def move_duration_s(distance_um: float, speed_um_s: float) -> float:
    """How long a MoveTo over distance_um at a mean of at most speed_um_s takes (its peak is 1.875 x the mean): what
    the engine's deadlines on moves are planned from (engine.deadlines)."""
    return max(1.875 * distance_um / speed_um_s, 1e-3)


@dataclass
class ScanMotion(MotionProgram):
    """A planned trajectory played from t_start_s on a scan clock of its own: pausing stops that clock, so resume
    continues where it stopped, and the clock may run slower than real time (speed_factor below 1) when the camera
    delivers too few frames for the registration to keep the overlap it needs at the planned speed.

    The clock is piecewise linear: each segment (from wall time t, scan time s, rate r) holds until the next, and the
    recent segments are kept so that a frame's scan time is found from its exposure time even after a change."""

    trajectory: Trajectory
    t_start_s: float
    _segments: list[tuple[float, float, float]] = field(default_factory=list)
    _paused: bool = False
    _speed_factor: float = 1.0

    _KEPT_SEGMENTS: ClassVar[int] = 256

    def __post_init__(self) -> None:
        self._segments = [(self.t_start_s, 0.0, 1.0)]

    def scan_time_s(self, t_s: float) -> float:
        segments = self._segments
        index = len(segments) - 1
        while index > 0 and segments[index][0] > t_s:
            index -= 1
        t_from, scan_from, rate = segments[index]
        if t_s <= t_from:
            return scan_from
        return scan_from + rate * (t_s - t_from)

    def _set_rate(self, t_s: float, rate: float) -> None:
        t_s = max(t_s, self._segments[-1][0])
        self._segments.append((t_s, self.scan_time_s(t_s), rate))
        del self._segments[: -self._KEPT_SEGMENTS]

    def setpoint_um(self, t_s: float) -> np.ndarray:
        return self.trajectory.position_at(self.scan_time_s(t_s))

    def planned_at_scan_time(self, scan_t_s: float) -> np.ndarray:
        """The planned point at the planned time nearest to scan_t_s (the paper's t')."""
        index = int(self.trajectory.nearest_index(scan_t_s))
        return self.trajectory.xy_um[index]

    def pause(self, t_s: float) -> None:
        if not self._paused:
            self._paused = True
            self._set_rate(t_s, 0.0)

    def resume(self, t_s: float) -> None:
        if self._paused:
            self._paused = False
            self._set_rate(t_s, self._speed_factor)

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def speed_factor(self) -> float:
        """The scan clock's rate while not paused: 1 plays the plan as planned."""
        return self._speed_factor

    def set_speed_factor(self, t_s: float, factor: float) -> None:
        """From t_s on, play the plan at factor (0 < factor <= 1) of its planned speed (kept for resume if paused)."""
        if not (math.isfinite(factor) and 0.0 < factor <= 1.0):
            raise ValueError(f"speed factor must be in (0, 1], got {factor!r}")
        self._speed_factor = float(factor)
        if not self._paused:
            self._set_rate(t_s, self._speed_factor)

    def done(self, t_s: float) -> bool:
        return self.scan_time_s(t_s) >= self.trajectory.duration_s


def clamp_to_workspace(point_um: np.ndarray, half_x_um: float, half_y_um: float) -> tuple[np.ndarray, bool]:
    """The point limited to the linear workspace, and whether it had to be limited."""
    clamped = np.array([min(max(point_um[0], -half_x_um), half_x_um), min(max(point_um[1], -half_y_um), half_y_um)])
    return clamped, bool(clamped[0] != point_um[0] or clamped[1] != point_um[1])
