"""Is the camera late or gone? The ladder the control tick applies while a state works on the camera's frames.

Why a ladder: the frames' deadline (engine.deadlines: factor x one frame period + allowance, about 1 s at 120 fps)
tells a camera that has stopped from one that delivers, but not from a computer too busy to hand the frames over:
on a loaded 2-core machine the simulated camera's frames stopped for over a second in phi calibrations that then
completed. Past the deadline the engine says so (camera.late, once per episode) and waits; past
camera_gone_fault_s it faults, the camera gone; frames again after a warning are camera.on_time.
"""

from __future__ import annotations

import logging
import math

from engine.events import EventCode, EventLog

log = logging.getLogger(__name__)


class CameraWatch:
    """The camera's ladder: on time, late (a warning), gone (the caller faults with the cause returned)."""

    def __init__(self, late_s: float, gone_s: float, frame_period_s: float, events: EventLog) -> None:
        if not (math.isfinite(gone_s) and gone_s >= late_s > 0.0):
            raise ValueError(
                f"camera_gone_fault_s must be at least the frames' deadline ({late_s:.3g} s), got {gone_s!r}"
            )
        self._late_s = late_s
        self._gone_s = gone_s
        self._frame_period_s = frame_period_s
        self._events = events
        self._late = False

    @property
    def late(self) -> bool:
        """A late episode is in progress (warned, not yet over)."""
        return self._late

    def check(self, waited_s: float, state: str) -> str | None:
        """waited_s since the newest frame (or since the state began) in `state`; the fault cause once the camera
        counts as gone, None otherwise (a warning event at the first check past the deadline, camera.on_time at
        the first within it after that)."""
        if waited_s <= self._late_s:
            if self._late:
                self._late = False
                self._events.append(EventCode.camera_on_time, f"The camera delivers frames again ({state}).")
            return None
        if waited_s > self._gone_s:
            self._late = False
            return (
                f"camera: no frame for {waited_s:.1f} s in {state} (planned one every "
                f"{1000 * self._frame_period_s:.0f} ms; waited up to {self._gone_s:g} s)"
            )
        if not self._late:
            self._late = True
            message = (
                f"The camera is late: no frame for {waited_s:.1f} s in {state} (the computer may be busy). The "
                f"instrument waits; it stops if this lasts {self._gone_s:g} s."
            )
            log.warning("%s", message)
            self._events.append(EventCode.camera_late, message, waited_ms=round(1e3 * waited_s), state=state)
        return None

    def reset(self) -> None:
        """The state that worked on frames has been left: a new episode starts afresh."""
        self._late = False
