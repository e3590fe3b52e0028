"""The motion in force and where the tip is commanded: what the 1 kHz tick follows and what the commands change.

Every job of the engine moves the tip through this one object (a scan's approach and its motion, a move to the laser
target, homing, a calibration leg, a hold), so the program the tick plays and the program the control loop's process
plays (engine.control_process, live) are always the same one.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable

import numpy as np

from engine.clock import Clock
from engine.control_process import ControlProcess
from engine.motion import Hold, MotionProgram, MoveTo


class MotionControl:
    """Owns the current motion program, the last commanded tip position and its recent history, and the settle
    timer of the phase in progress.

    Fields marked "under lock" are shared between the control tick, the acquisition and the commands, and are read
    and written only with `lock` held (the engine's one RLock). The settle timer is the control tick's (commands only
    reset it, under lock, when they start a move).
    """

    def __init__(
        self,
        lock: threading.RLock,
        clock: Clock,
        approach_speed_um_s: float,
        settle_s: float,
        arrival_tolerance_um: float,
        history_samples: int,
    ) -> None:
        self.lock = lock
        self._clock = clock
        self._approach_speed_um_s = approach_speed_um_s
        self._settle_s = settle_s
        self._arrival_tolerance_um = arrival_tolerance_um
        self.program: MotionProgram = Hold(np.zeros(2))
        """Under lock: what the tick plays."""
        self.last_commanded_um = np.zeros(2)
        """Under lock: the tip position the newest tick commanded."""
        self._commanded: deque[tuple[float, float, float]] = deque(maxlen=history_samples)
        self._measured: deque[tuple[float, float, float]] = deque(maxlen=history_samples)
        self._settle_deadline_s: float | None = None
        self.control_process: ControlProcess | None = None
        """Live with the loop in a process of its own (engine.runner.LiveRunner): every program change is sent to it."""

    def set(self, program: MotionProgram, servo_on: bool) -> None:
        """Make program the current motion (or tell the loop a paused or resumed scan changed); under lock. servo_on:
        the servo's correction is added to it."""
        self.program = program
        if self.control_process is not None:
            self.control_process.send_program(program, servo_on)

    def hold_here(self) -> None:
        """Hold where the tip is commanded at the next tick (e-stop, fault, abort, a scan's end); under lock."""
        self.program = Hold(self.last_commanded_um.copy())
        if self.control_process is not None:
            self.control_process.hold_here()

    @property
    def settle_s(self) -> float:
        return self._settle_s

    def start_move(self, goal_um: np.ndarray, speed_um_s: float | None = None) -> MoveTo:
        """A straight move from where the tip is commanded to goal_um (at the approach speed unless told); the move,
        whose duration the caller's deadline is planned from."""
        with self.lock:
            self._settle_deadline_s = None
            move = MoveTo(
                self.last_commanded_um.copy(),
                np.asarray(goal_um, dtype=float),
                self._clock.now_s(),
                speed_um_s or self._approach_speed_um_s,
            )
            self.set(move, servo_on=False)
        return move

    def arrived(self) -> bool:
        """The newest encoder readback is within the arrival tolerance of where the tip is commanded: the tip is
        where the motion put it (False before the first readback)."""
        with self.lock:
            if not self._measured:
                return False
            _, x_um, y_um = self._measured[-1]
            offset_um = math.hypot(x_um - float(self.last_commanded_um[0]), y_um - float(self.last_commanded_um[1]))
        return offset_um <= self._arrival_tolerance_um

    def record_commanded(self, t_s: float, commanded_um: np.ndarray) -> None:
        """The tick at t_s commanded commanded_um; under lock."""
        self.last_commanded_um = commanded_um.copy()
        self._commanded.append((t_s, float(commanded_um[0]), float(commanded_um[1])))

    def record_measured(self, t_s: float, measured_um: np.ndarray) -> None:
        """The encoders read measured_um (tip, through the forward model) at the tick t_s; under lock."""
        self._measured.append((t_s, float(measured_um[0]), float(measured_um[1])))

    def kinematic_at(self, t_s: float) -> np.ndarray | None:
        """Where the kinematics put the tip at t_s: the encoder readback interpolated between the readings around
        t_s; past the newest reading, that reading moved on by the commanded motion since (the readback comes every
        few ticks, a frame's exposure may fall after it). None before the first tick."""
        with self.lock:
            measured = list(self._measured)
        if not measured:
            return self.commanded_at(t_s)
        times = np.array([m[0] for m in measured])
        if t_s > times[-1]:
            newest = np.array(measured[-1][1:])
            then, now = self.commanded_at(times[-1]), self.commanded_at(t_s)
            return newest if then is None or now is None else newest + (now - then)
        values = np.array([m[1:] for m in measured])
        return np.array([np.interp(t_s, times, values[:, 0]), np.interp(t_s, times, values[:, 1])])

    def commanded_at(self, t_s: float) -> np.ndarray | None:
        """The commanded tip position at the first tick at or after t_s in the recent history (the newest if t_s is
        later than all of it), or None before the first tick."""
        with self.lock:
            history = list(self._commanded)
        if not history:
            return None
        times = np.array([h[0] for h in history])
        index = int(np.clip(np.searchsorted(times, t_s), 0, len(history) - 1))
        return np.array(history[index][1:])

    def after_settle(self, t_s: float, then: Callable[[], object]) -> None:
        """Called each tick once the phase's motion is done: then() once the tip has been still for settle_s and the
        readback says it arrived (a stalled motor keeps it waiting: the phase's deadline ends that wait)."""
        if self._settle_deadline_s is None:
            self._settle_deadline_s = t_s + self._settle_s
        elif t_s >= self._settle_deadline_s and self.arrived():
            self._settle_deadline_s = None
            then()
