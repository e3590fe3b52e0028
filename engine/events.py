"""The ordered record of what the instrument did, was asked to do and refused.

One EventLog per session. Every state change, command (accepted or refused, with who sent it), fault, laser
decision, scan and calibration milestone is appended here, so an operator, a supervisor or a test can answer "what
happened, in which order, and why was that refused?" from one place. Events carry a gap-free sequence number, so
a consumer that saw seq n and then n + 2 knows it missed one.

Every event carries an EventCode saying what happened ("laser.pulse", "scan.completed"), one code per distinct
occurrence, and its EventKind (the family a log view filters on) follows from the code. The message is the sentence
for people and may be reworded at any time: a program that reacts to an event compares its code, never its message.

Ordering: append() takes the log's lock, stamps the next seq and the clock time, stores the event and calls the
listeners before releasing the lock, so t_s never decreases along seq (for a monotonic clock) and every listener
sees every event exactly once, in seq order, whichever thread appended it.

Listeners run synchronously on the appending thread, which may be the 1 kHz control thread and may hold engine
locks (the state machine, the laser interlock). A listener must therefore be quick, never block, and never call back
into the engine: it hands the event on, for example by publishing it on an engine.publish.Topic that the server's
writers and viewers drain. An exception raised by a listener is logged and counted, never propagated into the engine.

Memory: the log keeps the most recent max_events events (default 100 000). A typical command event takes about
0.7 kB, and at human command rates a session produces a few thousand events, a few MB, so the bound is not reached
in normal use; it exists so that a runaway producer (a device error re-reported every control tick) cannot take
more than about 70 MB. When it is reached the oldest events are discarded and counted in dropped_count; listeners
(the persistent record) have still seen them all. append() costs about 12 us, mostly the JSON copy of the details.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from types import MappingProxyType
from typing import TextIO

from engine.clock import Clock
from engine.json_types import JsonDict, JsonValue

logger = logging.getLogger(__name__)

DEFAULT_MAX_EVENTS = 100_000


class EventKind(str, Enum):
    state = "state"
    command = "command"
    refusal = "refusal"
    fault = "fault"
    laser = "laser"
    scan = "scan"
    calibration = "calibration"
    device = "device"
    info = "info"


class EventCode(str, Enum):
    """What happened, as a stable dotted name; each code belongs to one EventKind (its kind attribute).

    Grouped by who appends them: the state machine (engine.instrument_state), the laser interlock
    (engine.laser_interlock), the engine's scans, aiming and calibration, and the console server's session.
    """

    kind: EventKind

    def __new__(cls, value: str, kind: EventKind) -> EventCode:
        member = str.__new__(cls, value)
        member._value_ = value
        member.kind = kind
        return member

    # the state machine
    command_accepted = "command.accepted", EventKind.command
    command_refused = "command.refused", EventKind.refusal
    state_changed = "state.changed", EventKind.state
    completion_ignored = "state.completion_ignored", EventKind.info
    fault_entered = "fault.entered", EventKind.fault
    """The instrument entered fault; details["cause"] says why."""
    fault_reported = "fault.reported", EventKind.fault
    """Another cause reported while already in fault or estop (each cause once)."""
    action_failed = "fault.action_failed", EventKind.fault
    """A state's entry or exit action failed after the failure that already decided the transition."""
    # the laser interlock
    laser_arm_refused = "laser.arm_refused", EventKind.laser
    laser_armed = "laser.armed", EventKind.laser
    laser_arm_expired = "laser.arm_expired", EventKind.laser
    laser_disarmed = "laser.disarmed", EventKind.laser
    laser_fire_refused = "laser.fire_refused", EventKind.laser
    laser_fire_permitted = "laser.fire_permitted", EventKind.laser
    laser_interlock_latched = "laser.interlock_latched", EventKind.laser
    laser_interlock_reset = "laser.interlock_reset", EventKind.laser
    # the engine: aiming and firing
    laser_aimed = "laser.aimed", EventKind.laser
    laser_pulse = "laser.pulse", EventKind.laser
    """A pulse was delivered; details["probe_drive_um"] is where the probe was (drive frame)."""
    laser_pulse_cut_short = "laser.pulse_cut_short", EventKind.laser
    """The laser's hardware-enable input opened during a pulse, which ended it at once."""
    laser_shut_off = "laser.shut_off", EventKind.laser
    laser_watchdog_late = "laser.watchdog_late", EventKind.laser
    """The laser's hardware watchdog held it off while it was not firing (the console late, not gone): a warning;
    an armed laser is disarmed, and the latch is cleared."""
    """E-stop or fault: the trigger was driven low and the laser latched off until reset."""
    # the engine: scans (an ended scan's code is scan.<its ScanStatus>, see scan_end_code)
    scan_started = "scan.started", EventKind.scan
    scan_completed = "scan.completed", EventKind.scan
    scan_stopped = "scan.stopped", EventKind.scan
    scan_aborted = "scan.aborted", EventKind.scan
    scan_faulted = "scan.faulted", EventKind.scan
    scan_slowed = "scan.slowed", EventKind.scan
    """Too few camera frames for the planned speed: the scan plays slower (details: speed_factor, frame_rate_hz)."""
    scan_speed_restored = "scan.speed_restored", EventKind.scan
    """The camera keeps up again: the scan plays at its planned speed."""
    # the engine: the position estimate (engine.position_filter)
    tracking_diverged = "tracking.diverged", EventKind.scan
    """The camera's registrations disagree with the kinematics: the estimate falls back to the kinematics."""
    tracking_lost = "tracking.lost", EventKind.scan
    """No usable camera frame for a while: the estimate falls back to the kinematics."""
    tracking_restored = "tracking.restored", EventKind.scan
    """The camera agrees with the kinematics again: its registrations are fused again."""
    # the engine: calibration
    calibration_loaded = "calibration.loaded", EventKind.calibration
    calibration_saved = "calibration.saved", EventKind.calibration
    background_captured = "calibration.background_captured", EventKind.calibration
    background_failed = "calibration.background_failed", EventKind.calibration
    phi_calibrated = "calibration.phi_calibrated", EventKind.calibration
    phi_failed = "calibration.phi_failed", EventKind.calibration
    """The mosaic did not track the calibration scans."""
    phi_rejected = "calibration.phi_rejected", EventKind.calibration
    """The calibration scans disagree by more than the tolerance: no phi is kept."""
    # the console server
    session_started = "session.started", EventKind.info
    scan_interrupted = "scan.interrupted", EventKind.info
    """A scan of an earlier server session that stopped while it ran (logged by the next session at start-up)."""
    control_late = "control.late", EventKind.device
    """The 1 kHz loop produced no tick for control_stall_s (a busy computer): a warning, once per episode."""
    control_on_time = "control.on_time", EventKind.device
    deadline_late = "deadline.late", EventKind.device
    """A motion or routine passed its deadline (engine.deadlines): a warning; the fault comes after the grace."""
    camera_late = "camera.late", EventKind.device
    """No camera frame for the frames' deadline in a state that works on frames (a busy computer, or a camera going):
    a warning, once per episode; the fault comes at EngineSettings.camera_gone_fault_s."""
    camera_on_time = "camera.on_time", EventKind.device
    storage_full = "storage.full", EventKind.device
    """The data disk is full: the running scan was stopped, its last whole snapshot kept on disk."""


SCAN_END_CODES = frozenset(
    {EventCode.scan_completed, EventCode.scan_stopped, EventCode.scan_aborted, EventCode.scan_faulted}
)


_SCAN_END_CODE_BY_STATUS = {code.value.removeprefix("scan."): code for code in SCAN_END_CODES}


def scan_end_code(status: str) -> EventCode:
    """The code of a scan that ended with this ScanStatus value ("completed", "aborted", ...)."""
    try:
        return _SCAN_END_CODE_BY_STATUS[status]
    except KeyError:
        raise ValueError(f"{status!r} is not the status of an ended scan") from None


@dataclass(frozen=True)
class Event:
    """One entry of the log. details is a read-only view of JSON values (a private copy of what was appended, as
    json.loads returns it: lists and dicts)."""

    seq: int
    t_s: float
    code: EventCode
    message: str
    details: Mapping[str, JsonValue]

    @property
    def kind(self) -> EventKind:
        return self.code.kind

    def as_dict(self) -> JsonDict:
        """Plain JSON-able form, as written to JSON Lines and sent to clients."""
        return {
            "seq": self.seq,
            "t_s": self.t_s,
            "kind": self.kind.value,
            "code": self.code.value,
            "message": self.message,
            "details": dict(self.details),
        }


EventListener = Callable[[Event], None]


def jsonable_details(details: Mapping[str, object]) -> JsonDict:
    """A private JSON copy of event details; raises ValueError naming the first key whose value is not JSON.

    Takes any object, not only JsonValue: details come from callers across the engine (and from a console command's
    body), and this is the check that refuses what is not JSON, with the key that holds it.

    Checked at append time rather than when the log is written, so the code that produced a bad value is the code
    that fails. Non-finite floats are refused because browsers' JSON parsers reject NaN and Infinity.
    """
    clean: JsonDict = {}
    for key, value in details.items():
        if not isinstance(key, str):
            raise ValueError(f"event detail keys must be strings, got {key!r}")
        try:
            clean[key] = json.loads(json.dumps(value, allow_nan=False))
        except (TypeError, ValueError) as error:
            raise ValueError(f"event detail {key!r} is not JSON-able ({type(value).__name__}): {error}") from None
    return clean


class EventLog:
    """Thread-safe, ordered, bounded log of Events stamped by the injected clock."""

    def __init__(self, clock: Clock, max_events: int = DEFAULT_MAX_EVENTS) -> None:
        if max_events < 1:
            raise ValueError(f"max_events must be at least 1, got {max_events}")
        self._clock = clock
        self._events: deque[Event] = deque(maxlen=max_events)
        self._next_seq = 1
        self._dropped_count = 0
        self._listeners: tuple[EventListener, ...] = ()
        self._listener_failures = 0
        self._dispatching = False
        self._lock = threading.RLock()

    @property
    def max_events(self) -> int:
        return self._events.maxlen or 0

    @property
    def dropped_count(self) -> int:
        """Events discarded from memory because the log reached max_events."""
        return self._dropped_count

    @property
    def listener_failures(self) -> int:
        """Exceptions raised by listeners so far (each was logged)."""
        return self._listener_failures

    @property
    def last_seq(self) -> int:
        """seq of the latest event, 0 before the first."""
        return self._next_seq - 1

    def __len__(self) -> int:
        return len(self._events)

    def append(self, code: EventCode, message: str, **details: JsonValue) -> Event:
        """Record one event and hand it to every listener; returns the stored Event."""
        if not isinstance(code, EventCode):
            raise ValueError(f"code must be an EventCode, got {code!r}")
        if "\n" in message or "\r" in message:
            raise ValueError(f"an event message is one line, got {message!r}")
        clean = MappingProxyType(jsonable_details(details))
        with self._lock:
            if self._dispatching:
                # Same thread, inside a listener: a nested append would reach the remaining listeners before the
                # event they are still waiting for, breaking the seq order every listener relies on.
                raise RuntimeError("an event listener must not append to the event log it listens to")
            event = Event(self._next_seq, self._clock.now_s(), code, message, clean)
            self._next_seq += 1
            if len(self._events) == self._events.maxlen:
                self._dropped_count += 1
            self._events.append(event)
            self._dispatch(event)
        return event

    def _dispatch(self, event: Event) -> None:
        self._dispatching = True
        try:
            for listener in self._listeners:
                try:
                    listener(event)
                except Exception:
                    self._listener_failures += 1
                    logger.exception("event listener %r failed on event %d", listener, event.seq)
        finally:
            self._dispatching = False

    def subscribe(self, listener: EventListener) -> Callable[[], None]:
        """Call listener(event) after every future append; returns a function that unsubscribes it."""
        with self._lock:
            self._listeners = (*self._listeners, listener)

        def unsubscribe() -> None:
            with self._lock:
                self._listeners = tuple(known for known in self._listeners if known is not listener)

        return unsubscribe

    def events(
        self,
        since_seq: int | None = None,
        kinds: Iterable[EventKind] | None = None,
        t_from_s: float | None = None,
        t_to_s: float | None = None,
        scan_id: str | int | None = None,
        codes: Iterable[EventCode] | None = None,
    ) -> list[Event]:
        """Retained events in seq order that match every given filter.

        since_seq: only events after it (seq > since_seq), the usual "what is new since I last looked". t_from_s and
        t_to_s bound t_s inclusively. scan_id matches details["scan_id"]. kinds and codes: any of these.
        """
        wanted_kinds = frozenset(kinds) if kinds is not None else None
        wanted_codes = frozenset(codes) if codes is not None else None
        with self._lock:
            if since_seq is None:
                candidates = list(self._events)
            else:
                # New events sit at the end: walk back from the newest, so polling for the latest few is cheap.
                newer: list[Event] = []
                for event in reversed(self._events):
                    if event.seq <= since_seq:
                        break
                    newer.append(event)
                candidates = newer[::-1]
        return [
            event
            for event in candidates
            if (wanted_kinds is None or event.kind in wanted_kinds)
            and (wanted_codes is None or event.code in wanted_codes)
            and (t_from_s is None or event.t_s >= t_from_s)
            and (t_to_s is None or event.t_s <= t_to_s)
            and (scan_id is None or event.details.get("scan_id") == scan_id)
        ]

    def to_jsonl(self, target: str | Path | TextIO) -> int:
        """Write the retained events as JSON Lines (one Event.as_dict() per line) to a path or an open text file.

        Returns the number of events written. A path is overwritten.
        """
        lines = [json.dumps(event.as_dict(), allow_nan=False) + "\n" for event in self.events()]
        if isinstance(target, (str, Path)):
            with open(target, "w", encoding="utf-8") as stream:
                stream.writelines(lines)
        else:
            target.writelines(lines)
        return len(lines)
