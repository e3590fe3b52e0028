"""Deadlines on everything the engine waits for: a motion and its settle, a calibration routine, the laser's aim, a
pulse, the camera's next frame.

Why: a step that waits for a device (the tip to arrive, frames to come) would otherwise wait for ever when the device
stops answering without raising an error: a motor that stalls, a camera that stops delivering, a readback that
freezes. Each such step is given, when it starts, a limit derived from what it plans to do (distance over speed,
frames over frame rate, the pulse's length):

    limit_s = deadline_planned_factor x planned_s + deadline_allowance_s      (engine.engine_settings)

The control tick checks the deadlines in force every tick. One that has passed is first late: a warning
(deadline.late, once) that says what is taking longer than planned, and the instrument goes on waiting for
deadline_grace_s more, since on a busy computer the devices' readings and the simulated devices themselves run late
(a homing planned at 0.7 s took over 2.4 s at a load average of 12, and completed). One that passes its grace too is
a fault whose cause says in plain words what did not finish and within what time ("laser aim: the move to the target
did not end within 7.2 s (planned 1.1 s)"), and the fault's entry actions hold the tip and latch the laser off.

Slots: a state's whole operation (homing, the aim, the darkfield routine, a pulse) and the step within it in
progress (an aiming move, a phi leg, a scan's approach or run) each hold at most one deadline; starting a slot again
replaces its deadline (the next move, a scan re-planned at a new speed). Every deadline ends when the state that
started it is left (the engine clears the watch on leaving every state that works towards another).
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass, replace
from enum import Enum

from engine.events import EventCode, EventLog

log = logging.getLogger(__name__)


class DeadlineSlot(str, Enum):
    operation = "operation"
    """The state's whole operation: homing, the laser's aim, the darkfield routine, a pulse."""
    step = "step"
    """The step within it in progress: an aiming move, a phi leg, a scan's approach or its run."""


@dataclass(frozen=True)
class Deadline:
    """What is waited for (a phrase the fault cause starts with), what it planned to take and the limit it got."""

    what: str
    planned_s: float
    limit_s: float
    started_s: float
    grace_s: float = 0.0
    late: bool = False

    @property
    def expires_s(self) -> float:
        """When it is late (a warning)."""
        return self.started_s + self.limit_s

    @property
    def fails_s(self) -> float:
        """When it is a fault."""
        return self.expires_s + self.grace_s

    @property
    def cause(self) -> str:
        """The fault cause once the deadline and its grace have passed."""
        return f"{self.what} did not end within {self.limit_s + self.grace_s:.1f} s (planned {self.planned_s:.1f} s)"

    @property
    def warning(self) -> str:
        """What the deadline.late event says."""
        return (
            f"{self.what[:1].upper()}{self.what[1:]} is taking longer than planned ({self.limit_s:.1f} s allowed; the "
            f"computer may be busy): the instrument waits up to {self.grace_s:g} s more before it stops."
        )


class DeadlineWatch:
    """The deadlines in force, one per slot; written by the commands, the control tick and the acquisition, so
    guarded by a lock of its own (never held while calling out)."""

    def __init__(self, planned_factor: float, allowance_s: float, grace_s: float, events: EventLog) -> None:
        if not (math.isfinite(planned_factor) and planned_factor >= 1.0):
            raise ValueError(f"deadline_planned_factor must be at least 1, got {planned_factor!r}")
        if not (math.isfinite(allowance_s) and allowance_s > 0.0):
            raise ValueError(f"deadline_allowance_s must be a positive number of seconds, got {allowance_s!r}")
        if not (math.isfinite(grace_s) and grace_s >= 0.0):
            raise ValueError(f"deadline_grace_s must be a number of seconds >= 0, got {grace_s!r}")
        self._planned_factor = float(planned_factor)
        self._allowance_s = float(allowance_s)
        self._grace_s = float(grace_s)
        self._events = events
        self._lock = threading.Lock()
        self._deadlines: dict[DeadlineSlot, Deadline] = {}

    def limit_s(self, planned_s: float) -> float:
        """The time allowed for something planned to take planned_s."""
        return self._planned_factor * planned_s + self._allowance_s

    def start(self, slot: DeadlineSlot, what: str, planned_s: float, now_s: float, extra_s: float = 0.0) -> Deadline:
        """From now_s, `what` must end within limit_s(planned_s) + extra_s; replaces the slot's deadline. extra_s:
        for a step that also waits for camera frames, the time the camera may be late before it counts as gone
        (engine.camera_watch), so that a late camera is told apart from a step that does not end."""
        planned_s = max(float(planned_s), 0.0)
        deadline = Deadline(what, planned_s, self.limit_s(planned_s) + extra_s, now_s, self._grace_s)
        with self._lock:
            self._deadlines[slot] = deadline
        return deadline

    def end(self, slot: DeadlineSlot) -> None:
        """What the slot waited for has ended in time."""
        with self._lock:
            self._deadlines.pop(slot, None)

    def clear(self) -> None:
        """The state that started the deadlines has been left."""
        with self._lock:
            self._deadlines.clear()

    def in_force(self) -> list[Deadline]:
        with self._lock:
            return list(self._deadlines.values())

    def expired(self, now_s: float) -> Deadline | None:
        """The first deadline in force whose grace has passed by now_s (its slot is cleared), or None; a deadline
        that has become late by now_s is told (deadline.late) once."""
        failed: Deadline | None = None
        late: list[Deadline] = []
        with self._lock:
            for slot, deadline in list(self._deadlines.items()):
                if now_s > deadline.fails_s:
                    del self._deadlines[slot]
                    failed = deadline
                    break
                if now_s > deadline.expires_s and not deadline.late:
                    self._deadlines[slot] = replace(deadline, late=True)
                    late.append(deadline)
        for deadline in late:
            log.warning("%s", deadline.warning)
            self._events.append(EventCode.deadline_late, deadline.warning, planned_s=round(deadline.planned_s, 3))
        return failed
