"""The one state machine that decides which commands the instrument accepts.

Safety lives here, not in the UI: the server, the hand-held buttons and test harnesses all send Commands through
request(), and a command the current state does not allow is refused with a reason that names the state and what is
needed first, with nothing changed. Every command (accepted or refused, with its source), every state change and
every fault goes to the EventLog.

Current and desired state (as on the dVRK console): a command that starts an operation enters a transitional state
at once and sets the state the engine is working towards as *desired*; the engine reports the outcome with
complete(expected_state) or fail(cause). Homing, calibrating, scanning, moving_to_target and firing all work
towards ready. Everywhere else desired equals current. Stops are immediate: estop from every state, fault from every
state but estop (estop wins), power_off, pause, stop_scan and abort_scan take effect at once, since "at rest" in
ready and paused means holding still where the probe is, not returning anywhere.

Transitions (rows: commands; columns: the state the command is sent in; a cell names the state entered, "=" means
accepted without a state change, "-" means refused):

    command          disc  idle  homng ready calib scan  pause move  armed fire  fault estop
    connect          idle  -     -     -     -     -     -     -     -     -     -     -
    disconnect       -     disc  -     -     -     -     -     -     -     -     -     -
    power_on         -     homng -     -     -     -     -     -     -     -     -     -
    power_off        -     -     idle  idle  idle  idle  idle  idle  idle  -     -     -
    home             -     -     -     homng -     -     -     -     homng -     -     -
    calibrate        -     -     -     calib -     -     -     -     calib -     -     -
    start_scan       -     -     -     scan  -     -     -     -     scan  -     -     -
    pause            -     -     -     -     -     pause -     -     -     -     -     -
    resume           -     -     -     -     -     -     scan  -     -     -     -     -
    stop_scan        -     -     -     -     -     ready ready -     -     -     -     -
    abort_scan       -     -     -     -     ready ready ready ready -     -     -     -
    set_target       -     -     -     =     -     =     =     -     ready -     -     -
    move_to_target   -     -     -     move  -     -     -     -     move  -     -     -
    arm_laser        -     -     -     armed -     -     -     -     -     -     -     -
    disarm_laser     -     -     -     -     -     -     -     -     ready -     -     -
    fire_laser       -     -     -     -     -     -     -     -     fire  -     -     -
    estop            estop estop estop estop estop estop estop estop estop estop estop =
    reset            -     -     -     -     -     -     -     -     -     -     idle  idle

    disc = disconnected, homng = homing, calib = calibrating, scan = scanning, pause = paused,
    move = moving_to_target, armed = laser_armed, fire = firing.
    complete(): homing, calibrating, scanning, moving_to_target, firing -> ready.
    enter_fault(cause) / fail(cause): every state but estop -> fault.

Choices the matrix encodes:
- power_on enables the motors and homes them (idle -> homing, desired ready): the hall-sensor encoders are
  incremental, so an enabled axis that is not homed has nothing safe to do; home in ready re-homes.
- stop_scan ends a scan keeping its record as stopped, abort_scan ends it marked aborted (Bluesky's stop vs abort);
  abort_scan also abandons a calibration or a move to the target.
- set_target only records an aim point, so it is accepted during a scan; in laser_armed it returns to ready, because
  arming was for the previous aim point. Motion commands are accepted in laser_armed and leave it: leaving
  laser_armed disarms the laser (an exit action the engine registers), which is how any motion cancels arming.
- reset leads to idle with the motors off: after a fault or an e-stop a fresh power_on (which homes) is needed.
- firing accepts nothing but estop: the pulse is 40 ms and the engine reports its end with complete(firing).

Entry and exit actions (on_enter / on_exit) let the engine attach effects to states (disable the motors on entering
fault and estop, disarm the interlock on leaving laser_armed). They run synchronously under the machine's lock, in
order exit -> state change -> enter. An exception in an action sends the machine to fault with that cause, never
leaving it half-way: a failed exit action diverts the transition to fault (after the remaining exit actions ran); a
failed entry action stops that state's remaining entry actions, runs its exit actions and enters fault. Actions of
fault and estop themselves cannot divert anything: their failures are logged as fault events and the machine stays.
Actions receive the Transition and must be short (send a command to a device, flip a flag): an e-stop arriving
from another thread waits for the transition in progress.
Actions, gates and event listeners must not issue commands or transitions: such a call raises RuntimeError, which
faults the machine from an action, refuses the command from a gate and is logged by the EventLog from a listener.

Gates (set_gate) give the engine the last say on a command the table allows: a gate returns a refusal reason or
None. When it returns None the transition follows at once under the same lock, so a gate may also commit an effect
that must be atomic with acceptance, such as arming the laser interlock. estop cannot be gated.

Threads: requests, completions and faults may come from any thread (the control loop, the server); transitions are
serialised by an RLock. current, desired and state_snapshot() read an immutable snapshot without taking the lock,
so readers (and event listeners) never wait for a transition.

Over 400 lines because the transition table, the gates, desired and current state and the event log entries are one
safety contract; keeping them in one module means no command path can be added beside it.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum
from functools import cache
from types import MappingProxyType

from engine.clock import Clock
from engine.events import EventCode, EventLog, jsonable_details
from engine.json_types import JsonDict, JsonValue

logger = logging.getLogger(__name__)


class InstrumentState(str, Enum):
    disconnected = "disconnected"
    idle = "idle"  # devices open, motors off
    homing = "homing"
    ready = "ready"  # motors enabled, homed, holding still
    calibrating = "calibrating"
    scanning = "scanning"
    paused = "paused"
    moving_to_target = "moving_to_target"
    laser_armed = "laser_armed"
    firing = "firing"
    fault = "fault"
    estop = "estop"


class Command(str, Enum):
    connect = "connect"
    disconnect = "disconnect"
    power_on = "power_on"
    power_off = "power_off"
    home = "home"
    calibrate = "calibrate"
    start_scan = "start_scan"
    pause = "pause"
    resume = "resume"
    stop_scan = "stop_scan"
    abort_scan = "abort_scan"
    set_target = "set_target"
    move_to_target = "move_to_target"
    arm_laser = "arm_laser"
    disarm_laser = "disarm_laser"
    fire_laser = "fire_laser"
    estop = "estop"
    reset = "reset"


# Shorthand for the table below.
S = InstrumentState
C = Command

# The value that marks a command accepted without a state change.
STAY = None

_TABLE: dict[InstrumentState, dict[Command, InstrumentState | None]] = {
    S.disconnected: {C.connect: S.idle},
    S.idle: {C.disconnect: S.disconnected, C.power_on: S.homing},
    S.homing: {C.power_off: S.idle},
    S.ready: {
        C.power_off: S.idle,
        C.home: S.homing,
        C.calibrate: S.calibrating,
        C.start_scan: S.scanning,
        C.set_target: STAY,
        C.move_to_target: S.moving_to_target,
        C.arm_laser: S.laser_armed,
    },
    S.calibrating: {C.power_off: S.idle, C.abort_scan: S.ready},
    S.scanning: {
        C.power_off: S.idle,
        C.pause: S.paused,
        C.stop_scan: S.ready,
        C.abort_scan: S.ready,
        C.set_target: STAY,
    },
    S.paused: {
        C.power_off: S.idle,
        C.resume: S.scanning,
        C.stop_scan: S.ready,
        C.abort_scan: S.ready,
        C.set_target: STAY,
    },
    S.moving_to_target: {C.power_off: S.idle, C.abort_scan: S.ready},
    S.laser_armed: {
        C.power_off: S.idle,
        C.home: S.homing,
        C.calibrate: S.calibrating,
        C.start_scan: S.scanning,
        C.set_target: S.ready,
        C.move_to_target: S.moving_to_target,
        C.disarm_laser: S.ready,
        C.fire_laser: S.firing,
    },
    S.firing: {},
    S.fault: {C.reset: S.idle},
    S.estop: {C.reset: S.idle},
}
# estop is valid from every state and enters estop at once; in estop it is accepted and changes nothing.
for _state, _row in _TABLE.items():
    _row[C.estop] = STAY if _state is S.estop else S.estop

TRANSITIONS: Mapping[InstrumentState, Mapping[Command, InstrumentState | None]] = MappingProxyType(
    {state: MappingProxyType(row) for state, row in _TABLE.items()}
)

# Transitional states and the desired state the engine reports reaching with complete().
COMPLETES_TO: Mapping[InstrumentState, InstrumentState] = MappingProxyType(
    {S.homing: S.ready, S.calibrating: S.ready, S.scanning: S.ready, S.moving_to_target: S.ready, S.firing: S.ready}
)

# States whose own actions cannot divert a transition: they are where failures go.
_FAILURE_STATES = frozenset({S.fault, S.estop})
# Keys the machine writes into command events; request details may not reuse them.
_RESERVED_DETAIL_KEYS = frozenset({"command", "source", "from_state", "to_state"})


@dataclass(frozen=True)
class Decision:
    """The outcome of a request (or of complete / enter_fault / fail).

    reason says why it was refused or, for an accepted command whose state actions failed, the fault cause.
    to_state and desired_state are the machine's states once the request has been handled.
    """

    accepted: bool
    reason: str | None
    from_state: InstrumentState
    to_state: InstrumentState
    desired_state: InstrumentState


@dataclass(frozen=True)
class Transition:
    """What an entry or exit action is told. trigger is a command value, "complete" or "fault"."""

    from_state: InstrumentState
    to_state: InstrumentState
    trigger: str
    source: str


StateAction = Callable[[Transition], None]
Gate = Callable[[], str | None]


@dataclass(frozen=True)
class StateSnapshot:
    """The state at one time: current and desired, since when (clock s), and why it is in fault (None otherwise).

    Immutable: the machine replaces its snapshot on every transition, so a reader holds a consistent one.
    """

    current: InstrumentState
    desired: InstrumentState
    since_s: float
    fault_cause: str | None

    @property
    def valid_commands(self) -> list[Command]:
        """Commands the table allows in the current state (gates may still refuse), for the UI's buttons."""
        return _valid_commands(self.current)

    def as_dict(self) -> JsonDict:
        """The JSON document of the state, as the console reads it."""
        return {
            "current": self.current.value,
            "desired": self.desired.value,
            "since_s": self.since_s,
            "fault_cause": self.fault_cause,
            "valid_commands": [command.value for command in self.valid_commands],
        }


def _as_command(command: Command | str) -> Command:
    try:
        return Command(command)
    except ValueError:
        known = ", ".join(member.value for member in Command)
        raise ValueError(f"unknown command {command!r}; known commands: {known}") from None


def _join(states: list[InstrumentState]) -> str:
    names = [state.value for state in states]
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]


def _steps_to(start: InstrumentState, goals: frozenset[InstrumentState]) -> list[str] | None:
    """The shortest sequence of steps (a command to send, or a completion to wait for) from start to a goal.

    Breadth first over the table, trying the completion first and commands in declaration order, never through
    estop. None when no goal can be reached (only the engine can enter fault, say).
    """
    previous: dict[InstrumentState, tuple[InstrumentState, str] | None] = {start: None}
    queue = deque([start])
    while queue:
        state = queue.popleft()
        if state in goals:
            steps: list[str] = []
            while (link := previous[state]) is not None:
                state, step = link
                steps.append(step)
            return steps[::-1]
        edges: list[tuple[str, InstrumentState]] = []
        if state in COMPLETES_TO:
            edges.append((f"wait for {state.value} to complete", COMPLETES_TO[state]))
        edges.extend(
            (command.value, target)
            for command, target in TRANSITIONS[state].items()
            if command is not C.estop and target is not STAY
        )
        for step, target in edges:
            if target not in previous:
                previous[target] = (state, step)
                queue.append(target)
    return None


def _valid_commands(state: InstrumentState) -> list[Command]:
    """In declaration order, so the UI's buttons keep their places."""
    return [command for command in Command if command in TRANSITIONS[state]]


@cache
def refusal_reason(command: Command, state: InstrumentState) -> str:
    """Why the table refuses command in state, and what would be needed first; derived from the table itself."""
    valid_in = [candidate for candidate in InstrumentState if command in TRANSITIONS[candidate]]
    prefix = f"{command.value} refused in {state.value}"
    if any(TRANSITIONS[candidate][command] is state for candidate in valid_in):
        return f"{prefix}: already in {state.value} (valid only in {_join(valid_in)})"
    needs = f"{prefix}: valid only in {_join(valid_in)}"
    steps = _steps_to(state, frozenset(valid_in))
    return f"{needs}; first {', then '.join(steps)}" if steps else needs


class InstrumentStateMachine:
    """The instrument's operating state, desired and current, and the only way to change it."""

    def __init__(self, clock: Clock, events: EventLog) -> None:
        self._clock = clock
        self._events = events
        self._lock = threading.RLock()
        self._snapshot = StateSnapshot(S.disconnected, S.disconnected, clock.now_s(), None)
        self._entry_actions: dict[InstrumentState, list[StateAction]] = {state: [] for state in InstrumentState}
        self._exit_actions: dict[InstrumentState, list[StateAction]] = {state: [] for state in InstrumentState}
        self._gates: dict[Command, Gate] = {}
        self._busy = False
        self._fault_causes_logged: set[str] = set()

    # -- reading (lock-free) ------------------------------------------------------------------------------------

    @property
    def current(self) -> InstrumentState:
        return self._snapshot.current

    @property
    def desired(self) -> InstrumentState:
        return self._snapshot.desired

    def valid_commands(self) -> list[Command]:
        """Commands the table allows in the current state (gates may still refuse), for the UI's buttons."""
        return _valid_commands(self._snapshot.current)

    def state_snapshot(self) -> StateSnapshot:
        return self._snapshot

    # -- registration ---------------------------------------------------------------------------------------------

    def on_enter(self, state: InstrumentState, action: StateAction) -> None:
        with self._lock:
            self._entry_actions[InstrumentState(state)].append(action)

    def on_exit(self, state: InstrumentState, action: StateAction) -> None:
        with self._lock:
            self._exit_actions[InstrumentState(state)].append(action)

    def set_gate(self, command: Command | str, gate: Gate) -> None:
        """Install the engine's final check for command (one gate per command; a new one replaces the old)."""
        command = _as_command(command)
        if command is C.estop:
            raise ValueError("estop cannot be gated: it is valid from every state")
        with self._lock:
            self._gates[command] = gate

    # -- commands and engine reports ------------------------------------------------------------------------------

    def request(self, command: Command | str, *, source: str = "local", **details: JsonValue) -> Decision:
        """Accept or refuse one command; details (JSON values, e.g. scan_id) go into its event."""
        command = _as_command(command)
        if not source:
            raise ValueError("a request needs a source (who sent it)")
        clean = self._command_details(command, details)
        with self._lock:
            self._refuse_reentry(f"request({command.value})")
            before = self._snapshot
            row = TRANSITIONS[before.current]
            if command not in row:
                return self._refuse(command, source, refusal_reason(command, before.current), clean)
            gate_refusal = self._run_gate(command)
            if gate_refusal is not None:
                return self._refuse(
                    command, source, f"{command.value} refused in {before.current.value}: {gate_refusal}", clean
                )
            target = row[command]
            entered = before.current if target is STAY else target
            self._events.append(
                EventCode.command_accepted,
                f"{command.value} accepted in {before.current.value}",
                command=command.value,
                source=source,
                from_state=before.current.value,
                to_state=entered.value,
                **clean,
            )
            if target is not STAY:
                self._change(target, trigger=command.value, source=source)
            after = self._snapshot
            diverted = after.current is S.fault and target is not S.fault
            return Decision(True, after.fault_cause if diverted else None, before.current, after.current, after.desired)

    def complete(self, expected_state: InstrumentState) -> Decision:
        """The engine reached the desired state of the operation it was doing in expected_state.

        A completion that arrives after the state moved on (an e-stop during homing) is ignored and logged.
        """
        expected_state = InstrumentState(expected_state)
        if expected_state not in COMPLETES_TO:
            transitional = ", ".join(state.value for state in COMPLETES_TO)
            raise ValueError(f"{expected_state.value} is not a state that completes; those are: {transitional}")
        with self._lock:
            self._refuse_reentry(f"complete({expected_state.value})")
            before = self._snapshot
            if before.current is not expected_state:
                reason = f"completion of {expected_state.value} ignored in {before.current.value}"
                self._events.append(
                    EventCode.completion_ignored,
                    reason,
                    expected_state=expected_state.value,
                    current=before.current.value,
                )
                return Decision(False, reason, before.current, before.current, before.desired)
            self._change(COMPLETES_TO[expected_state], trigger="complete", source="engine")
            after = self._snapshot
            return Decision(True, after.fault_cause, before.current, after.current, after.desired)

    def enter_fault(self, cause: str, *, source: str = "engine") -> Decision:
        """Enter fault at once from any state but estop (estop wins); the first cause is kept while in fault."""
        if not cause:
            raise ValueError("a fault needs a cause")
        with self._lock:
            self._refuse_reentry("enter_fault")
            before = self._snapshot
            if before.current in _FAILURE_STATES:
                if cause not in self._fault_causes_logged:
                    self._fault_causes_logged.add(cause)
                    self._events.append(
                        EventCode.fault_reported,
                        f"fault reported in {before.current.value}: {cause}",
                        cause=cause,
                        source=source,
                        state=before.current.value,
                    )
                reason = (
                    "estop takes precedence over a fault"
                    if before.current is S.estop
                    else f"already in fault: {before.fault_cause}"
                )
                return Decision(False, reason, before.current, before.current, before.desired)
            self._change(S.fault, trigger="fault", source=source, cause=cause)
            after = self._snapshot
            return Decision(True, after.fault_cause, before.current, after.current, after.desired)

    def fail(self, cause: str) -> Decision:
        """The engine could not reach the desired state (homing failed, a move timed out): fault."""
        with self._lock:
            snapshot = self._snapshot
            if snapshot.current is not snapshot.desired:
                cause = f"{snapshot.current.value} towards {snapshot.desired.value} failed: {cause}"
            return self.enter_fault(cause)

    # -- internals ------------------------------------------------------------------------------------------------

    def _command_details(self, command: Command, details: Mapping[str, JsonValue]) -> JsonDict:
        """Validated details; for estop, which can never be refused, bad details are recorded instead of raised."""
        try:
            reserved = _RESERVED_DETAIL_KEYS.intersection(details)
            if reserved:
                raise ValueError(f"request detail keys {sorted(reserved)} are reserved for the command event")
            return jsonable_details(details)
        except ValueError as error:
            if command is not C.estop:
                raise
            return {"invalid_details": str(error)}

    def _refuse_reentry(self, what: str) -> None:
        if self._busy:
            raise RuntimeError(
                f"{what} called during a transition (from a state action, a gate or an event "
                f"listener): state actions must not change the state"
            )

    def _refuse(self, command: Command, source: str, reason: str, details: JsonDict) -> Decision:
        state = self._snapshot
        self._events.append(
            EventCode.command_refused,
            reason,
            command=command.value,
            source=source,
            from_state=state.current.value,
            to_state=state.current.value,
            **details,
        )
        return Decision(False, reason, state.current, state.current, state.desired)

    def _run_gate(self, command: Command) -> str | None:
        gate = self._gates.get(command)
        if gate is None:
            return None
        self._busy = True
        try:
            return gate()
        except Exception as error:
            logger.exception("gate of %s failed", command.value)
            return f"its check failed: {error!r}"
        finally:
            self._busy = False

    def _run_actions(
        self,
        actions: list[StateAction],
        kind: str,
        state: InstrumentState,
        transition: Transition,
        stop_at_failure: bool,
    ) -> list[str]:
        """Run actions in order; returns one cause per failure (kind is "entry" or "exit")."""
        failures: list[str] = []
        for action in list(actions):
            try:
                action(transition)
            except Exception as error:
                logger.exception("%s action of %s failed", kind, state.value)
                failures.append(f"{kind} action of {state.value} failed: {error!r}")
                if stop_at_failure:
                    break
        return failures

    def _log_unrouted_failures(self, failures: list[str], state: InstrumentState) -> None:
        for failure in failures:
            self._events.append(EventCode.action_failed, failure, cause=failure, state=state.value)

    def _change(self, target: InstrumentState, *, trigger: str, source: str, cause: str | None = None) -> None:
        """exit -> state change -> enter, diverting to fault when an action fails (lock held)."""
        self._busy = True
        try:
            while True:
                old = self._snapshot.current
                transition = Transition(old, target, trigger, source)
                failures = self._run_actions(self._exit_actions[old], "exit", old, transition, stop_at_failure=False)
                if failures and target not in _FAILURE_STATES:
                    target, trigger, cause = S.fault, "fault", failures[0]
                    failures = failures[1:]
                    transition = Transition(old, target, trigger, source)
                self._log_unrouted_failures(failures, old)
                self._fault_causes_logged = {cause} if target is S.fault and cause else set()
                if target is S.fault:
                    self._events.append(
                        EventCode.fault_entered,
                        f"fault in {old.value}: {cause}",
                        cause=cause,
                        source=source,
                        state=old.value,
                    )
                self._snapshot = StateSnapshot(
                    target, COMPLETES_TO.get(target, target), self._clock.now_s(), cause if target is S.fault else None
                )
                self._events.append(
                    EventCode.state_changed,
                    f"{old.value} -> {target.value}",
                    from_state=old.value,
                    to_state=target.value,
                    desired=self._snapshot.desired.value,
                    trigger=trigger,
                    source=source,
                )
                terminal = target in _FAILURE_STATES
                failures = self._run_actions(
                    self._entry_actions[target], "entry", target, transition, stop_at_failure=not terminal
                )
                if not failures:
                    return
                if terminal:
                    self._log_unrouted_failures(failures, target)
                    return
                target, trigger, cause = S.fault, "fault", failures[0]
        finally:
            self._busy = False
