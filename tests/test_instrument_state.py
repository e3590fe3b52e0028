"""The instrument state machine: the whole table, desired vs current, actions, faults, e-stop, concurrency."""

from __future__ import annotations

import threading

import pytest

import engine.instrument_state as instrument_state
from engine.clock import VirtualClock
from engine.events import EventCode, EventKind, EventLog
from engine.instrument_state import (
    COMPLETES_TO,
    STAY,
    TRANSITIONS,
    Command,
    InstrumentState,
    InstrumentStateMachine,
    Transition,
)

S = InstrumentState
C = Command

# How to reach every state from power-up: commands to send, or ("complete", state) / ("fault", cause) reports.
ROUTE: dict[InstrumentState, list] = {
    S.disconnected: [],
    S.idle: [C.connect],
    S.homing: [C.connect, C.power_on],
    S.ready: [C.connect, C.power_on, ("complete", S.homing)],
}
ROUTE[S.calibrating] = [*ROUTE[S.ready], C.calibrate]
ROUTE[S.scanning] = [*ROUTE[S.ready], C.start_scan]
ROUTE[S.paused] = [*ROUTE[S.scanning], C.pause]
ROUTE[S.moving_to_target] = [*ROUTE[S.ready], C.move_to_target]
ROUTE[S.laser_armed] = [*ROUTE[S.ready], C.arm_laser]
ROUTE[S.firing] = [*ROUTE[S.laser_armed], C.fire_laser]
ROUTE[S.fault] = [*ROUTE[S.ready], ("fault", "axis 2 following error")]
ROUTE[S.estop] = [*ROUTE[S.scanning], C.estop]

ABBREVIATIONS = {
    "disc": S.disconnected,
    "homng": S.homing,
    "calib": S.calibrating,
    "scan": S.scanning,
    "pause": S.paused,
    "move": S.moving_to_target,
    "armed": S.laser_armed,
    "fire": S.firing,
}


@pytest.fixture
def clock() -> VirtualClock:
    return VirtualClock(start_s=100.0)


@pytest.fixture
def log(clock: VirtualClock) -> EventLog:
    return EventLog(clock)


@pytest.fixture
def machine(clock: VirtualClock, log: EventLog) -> InstrumentStateMachine:
    return InstrumentStateMachine(clock, log)


def drive_to(machine: InstrumentStateMachine, clock: VirtualClock, state: InstrumentState) -> None:
    for step in ROUTE[state]:
        clock.advance(0.5)
        if isinstance(step, Command):
            assert machine.request(step, source="test").accepted
        elif step[0] == "complete":
            assert machine.complete(step[1]).accepted
        else:
            assert machine.enter_fault(step[1]).accepted
    assert machine.current is state


ALL_PAIRS = [(state, command) for state in InstrumentState for command in Command]


def test_the_documented_matrix_is_the_table() -> None:
    rows = [line.split() for line in instrument_state.__doc__.splitlines()]
    header = next(row for row in rows if row[:1] == ["command"])[1:]
    columns = [ABBREVIATIONS.get(name) or InstrumentState(name) for name in header]
    assert sorted(columns) == sorted(InstrumentState)
    for command in Command:
        cells = next(row for row in rows if row[:1] == [command.value] and len(row) == len(header) + 1)[1:]
        for state, cell in zip(columns, cells):
            row = TRANSITIONS[state]
            if cell == "-":
                assert command not in row, (command, state)
            elif cell == "=":
                assert command in row and row[command] is STAY, (command, state)
            else:
                assert row.get(command, "refused") is (ABBREVIATIONS.get(cell) or InstrumentState(cell)), (
                    command,
                    state,
                )


@pytest.mark.parametrize("state, command", ALL_PAIRS, ids=[f"{s.value}-{c.value}" for s, c in ALL_PAIRS])
def test_every_command_in_every_state_follows_the_table(
    machine: InstrumentStateMachine, clock: VirtualClock, log: EventLog, state: InstrumentState, command: Command
) -> None:
    drive_to(machine, clock, state)
    clock.advance(1.0)
    before = machine.state_snapshot()
    last_seq = log.last_seq
    decision = machine.request(command, source="tablet")
    new_events = log.events(since_seq=last_seq)

    if command not in TRANSITIONS[state]:
        assert not decision.accepted
        assert decision.reason.startswith(f"{command.value} refused in {state.value}: ")
        assert (decision.from_state, decision.to_state) == (state, state)
        assert machine.state_snapshot() == before
        assert [(event.code, event.kind, event.details["source"]) for event in new_events] == [
            (EventCode.command_refused, EventKind.refusal, "tablet")
        ]
        assert new_events[0].message == decision.reason
        return

    target = TRANSITIONS[state][command]
    assert decision.accepted and decision.reason is None
    assert new_events[0].code is EventCode.command_accepted and new_events[0].kind is EventKind.command
    assert new_events[0].details["command"] == command.value and new_events[0].details["source"] == "tablet"
    if target is STAY:
        assert machine.state_snapshot() == before
        assert len(new_events) == 1
    else:
        assert (machine.current, machine.desired) == (target, COMPLETES_TO.get(target, target))
        assert decision.to_state is target and decision.desired_state is machine.desired
        assert machine.state_snapshot().since_s == clock.now_s()
        assert [event.code for event in new_events] == [EventCode.command_accepted, EventCode.state_changed]
        assert (new_events[1].details["from_state"], new_events[1].details["to_state"]) == (state.value, target.value)


def test_refusals_name_the_state_and_what_is_needed(machine: InstrumentStateMachine, clock: VirtualClock) -> None:
    drive_to(machine, clock, S.idle)
    assert machine.request(C.start_scan).reason == (
        "start_scan refused in idle: valid only in ready or laser_armed; first power_on, then wait for homing to "
        "complete"
    )
    assert machine.request(C.fire_laser).reason == (
        "fire_laser refused in idle: valid only in laser_armed; first power_on, then wait for homing to complete, "
        "then arm_laser"
    )
    assert (
        machine.request(C.power_off).reason == "power_off refused in idle: already in idle (valid only in "
        "homing, ready, calibrating, scanning, paused, "
        "moving_to_target or laser_armed)"
    )
    machine.request(C.power_on)
    assert machine.request(C.disconnect).reason == "disconnect refused in homing: valid only in idle; first power_off"
    assert machine.request(C.reset).reason == "reset refused in homing: valid only in fault or estop"


def test_desired_and_current_during_homing(machine: InstrumentStateMachine, clock: VirtualClock) -> None:
    drive_to(machine, clock, S.idle)
    decision = machine.request(C.power_on)
    assert (decision.to_state, decision.desired_state) == (S.homing, S.ready)
    assert (machine.current, machine.desired) == (S.homing, S.ready)
    assert machine.state_snapshot().desired == "ready"

    stale = machine.complete(S.scanning)
    assert not stale.accepted and stale.reason == "completion of scanning ignored in homing"
    assert machine.current is S.homing

    clock.advance(2.0)
    done = machine.complete(S.homing)
    assert done.accepted and (done.from_state, done.to_state) == (S.homing, S.ready)
    assert (machine.current, machine.desired) == (S.ready, S.ready)
    assert machine.state_snapshot().since_s == clock.now_s()


def test_complete_rejects_states_that_do_not_complete(machine: InstrumentStateMachine) -> None:
    with pytest.raises(ValueError, match="ready is not a state that completes"):
        machine.complete(S.ready)


@pytest.mark.parametrize("transitional", list(COMPLETES_TO))
def test_every_operation_completes_to_ready(
    machine: InstrumentStateMachine, clock: VirtualClock, transitional: InstrumentState
) -> None:
    drive_to(machine, clock, transitional)
    assert machine.desired is S.ready
    assert machine.complete(transitional).accepted
    assert (machine.current, machine.desired) == (S.ready, S.ready)


def test_a_completion_after_an_estop_is_ignored(machine: InstrumentStateMachine, clock: VirtualClock) -> None:
    drive_to(machine, clock, S.homing)
    machine.request(C.estop, source="foot_switch")
    decision = machine.complete(S.homing)
    assert not decision.accepted and machine.current is S.estop


@pytest.mark.parametrize("state", list(InstrumentState))
def test_estop_from_every_state_is_immediate(
    machine: InstrumentStateMachine, clock: VirtualClock, log: EventLog, state: InstrumentState
) -> None:
    entered: list[Transition] = []
    machine.on_enter(S.estop, entered.append)
    drive_to(machine, clock, state)
    entries_before = len(entered)
    clock.advance(0.1)
    decision = machine.request(C.estop, source="hand_button")
    assert decision.accepted
    assert (machine.current, machine.desired) == (S.estop, S.estop)
    if state is S.estop:
        assert len(entered) == entries_before  # idempotent: no second entry
    else:
        assert entered[-1] == Transition(state, S.estop, "estop", "hand_button")
        assert log.events(kinds=[EventKind.state])[-1].details["to_state"] == "estop"


def test_estop_cannot_be_gated_and_is_entered_even_with_bad_details(
    machine: InstrumentStateMachine, clock: VirtualClock
) -> None:
    with pytest.raises(ValueError, match="estop cannot be gated"):
        machine.set_gate(C.estop, lambda: "no")
    drive_to(machine, clock, S.scanning)
    decision = machine.request(C.estop, source="ui", pressed_at=object())
    assert decision.accepted and machine.current is S.estop
    with pytest.raises(ValueError, match="'pressed_at' is not JSON-able"):
        machine.request(C.reset, source="ui", pressed_at=object())
    assert machine.current is S.estop


@pytest.mark.parametrize("state", [S.fault, S.estop])
def test_reset_leads_to_idle_with_motors_off(
    machine: InstrumentStateMachine, clock: VirtualClock, state: InstrumentState
) -> None:
    drive_to(machine, clock, state)
    decision = machine.request(C.reset, source="supervisor")
    assert decision.accepted and (machine.current, machine.desired) == (S.idle, S.idle)
    assert machine.state_snapshot().fault_cause is None
    assert not machine.request(C.start_scan).accepted


def test_reset_is_refused_everywhere_else() -> None:
    assert {state for state in InstrumentState if C.reset in TRANSITIONS[state]} == {S.fault, S.estop}


def test_enter_fault_from_any_state_but_estop(
    machine: InstrumentStateMachine, clock: VirtualClock, log: EventLog
) -> None:
    drive_to(machine, clock, S.scanning)
    clock.advance(0.3)
    decision = machine.enter_fault("registration lost for 50 frames")
    assert decision.accepted and (machine.current, machine.desired) == (S.fault, S.fault)
    snapshot = machine.state_snapshot()
    assert snapshot.fault_cause == "registration lost for 50 frames"
    assert snapshot.valid_commands == ["estop", "reset"]
    fault_event = log.events(kinds=[EventKind.fault])[-1]
    assert fault_event.details == {"cause": "registration lost for 50 frames", "source": "engine", "state": "scanning"}

    again = machine.enter_fault("second symptom")
    repeated = machine.enter_fault("second symptom")
    assert not again.accepted and again.reason == "already in fault: registration lost for 50 frames"
    assert not repeated.accepted
    assert machine.state_snapshot().fault_cause == "registration lost for 50 frames"
    assert [event.details["cause"] for event in log.events(kinds=[EventKind.fault])] == [
        "registration lost for 50 frames",
        "second symptom",
    ]

    machine.request(C.estop)
    in_estop = machine.enter_fault("motor controller silent")
    assert not in_estop.accepted and machine.current is S.estop


def test_fail_reports_the_operation_that_failed(machine: InstrumentStateMachine, clock: VirtualClock) -> None:
    drive_to(machine, clock, S.homing)
    decision = machine.fail("axis 1 did not reach its index")
    assert decision.accepted and machine.current is S.fault
    assert machine.state_snapshot().fault_cause == "homing towards ready failed: axis 1 did not reach its index"


def test_actions_run_exit_then_change_then_enter(machine: InstrumentStateMachine, clock: VirtualClock) -> None:
    calls: list[tuple[str, InstrumentState]] = []
    machine.on_exit(S.ready, lambda transition: calls.append(("exit ready", machine.current)))
    machine.on_enter(S.scanning, lambda transition: calls.append(("enter scanning 1", machine.current)))
    machine.on_enter(S.scanning, lambda transition: calls.append(("enter scanning 2", machine.current)))
    drive_to(machine, clock, S.scanning)
    assert calls == [("exit ready", S.ready), ("enter scanning 1", S.scanning), ("enter scanning 2", S.scanning)]


def test_an_entry_action_exception_sends_the_machine_to_fault(
    machine: InstrumentStateMachine, clock: VirtualClock, log: EventLog
) -> None:
    calls: list[str] = []

    def arm_then_break(transition: Transition) -> None:
        calls.append("enter laser_armed")
        raise RuntimeError("laser controller did not acknowledge")

    machine.on_enter(S.laser_armed, arm_then_break)
    machine.on_enter(S.laser_armed, lambda transition: calls.append("second entry action"))
    machine.on_exit(S.laser_armed, lambda transition: calls.append(f"exit laser_armed -> {transition.to_state.value}"))
    machine.on_enter(S.fault, lambda transition: calls.append(f"enter fault from {transition.from_state.value}"))
    drive_to(machine, clock, S.ready)

    decision = machine.request(C.arm_laser)
    assert decision.accepted and decision.to_state is S.fault
    assert decision.reason == "entry action of laser_armed failed: RuntimeError('laser controller did not acknowledge')"
    assert machine.current is S.fault and machine.state_snapshot().fault_cause == decision.reason
    assert calls == ["enter laser_armed", "exit laser_armed -> fault", "enter fault from laser_armed"]
    states = [(event.details["from_state"], event.details["to_state"]) for event in log.events(kinds=[EventKind.state])]
    assert states[-2:] == [("ready", "laser_armed"), ("laser_armed", "fault")]


def test_an_exit_action_exception_diverts_the_transition_to_fault(
    machine: InstrumentStateMachine, clock: VirtualClock
) -> None:
    entered_scanning: list[Transition] = []
    exits: list[str] = []

    def broken_exit(transition: Transition) -> None:
        raise OSError("CAN bus off")

    machine.on_exit(S.ready, broken_exit)
    machine.on_exit(S.ready, lambda transition: exits.append("second exit action still ran"))
    machine.on_enter(S.scanning, entered_scanning.append)
    drive_to(machine, clock, S.ready)
    decision = machine.request(C.start_scan)
    assert machine.current is S.fault and decision.to_state is S.fault
    assert decision.reason == "exit action of ready failed: OSError('CAN bus off')"
    assert entered_scanning == [] and exits == ["second exit action still ran"]


def test_failing_estop_actions_are_logged_and_estop_holds(
    machine: InstrumentStateMachine, clock: VirtualClock, log: EventLog
) -> None:
    def motors_off(transition: Transition) -> None:
        raise OSError("controller 2 unreachable")

    machine.on_exit(S.scanning, motors_off)
    machine.on_enter(S.estop, motors_off)
    drive_to(machine, clock, S.scanning)
    assert machine.request(C.estop).accepted
    assert machine.current is S.estop
    assert [event.message for event in log.events(kinds=[EventKind.fault])] == [
        "exit action of scanning failed: OSError('controller 2 unreachable')",
        "entry action of estop failed: OSError('controller 2 unreachable')",
    ]
    assert [event.code for event in log.events(kinds=[EventKind.fault])] == [EventCode.action_failed] * 2


def test_actions_cannot_issue_commands(machine: InstrumentStateMachine, clock: VirtualClock) -> None:
    machine.on_enter(S.paused, lambda transition: machine.request(C.resume))
    drive_to(machine, clock, S.scanning)
    decision = machine.request(C.pause)
    assert machine.current is S.fault
    assert "called during a transition" in decision.reason


def test_gates_refuse_with_their_reason_and_change_nothing(
    machine: InstrumentStateMachine, clock: VirtualClock, log: EventLog
) -> None:
    target: list[tuple[float, float]] = []
    machine.set_gate(C.move_to_target, lambda: None if target else "no target set")
    drive_to(machine, clock, S.ready)
    before = machine.state_snapshot()
    refused = machine.request(C.move_to_target, source="tablet")
    assert not refused.accepted and refused.reason == "move_to_target refused in ready: no target set"
    assert machine.state_snapshot() == before
    assert log.events(kinds=[EventKind.refusal])[-1].message == refused.reason

    target.append((250.0, -100.0))
    assert machine.request(C.move_to_target).accepted and machine.current is S.moving_to_target

    def broken_gate() -> str | None:
        raise KeyError("calibration")

    machine.set_gate(C.abort_scan, broken_gate)
    failed = machine.request(C.abort_scan)
    assert not failed.accepted and "its check failed" in failed.reason
    assert machine.current is S.moving_to_target


def test_request_details_reach_the_command_event(
    machine: InstrumentStateMachine, clock: VirtualClock, log: EventLog
) -> None:
    drive_to(machine, clock, S.ready)
    machine.request("start_scan", source="rest", scan_id="scan-7", plan="spiral")
    assert [event.kind for event in log.events(scan_id="scan-7")] == [EventKind.command]
    assert log.events(scan_id="scan-7")[0].details == {
        "command": "start_scan",
        "source": "rest",
        "from_state": "ready",
        "to_state": "scanning",
        "scan_id": "scan-7",
        "plan": "spiral",
    }
    with pytest.raises(ValueError, match="reserved"):
        machine.request(C.pause, source="rest", from_state="x")
    with pytest.raises(ValueError, match="unknown command 'launch'"):
        machine.request("launch")
    assert machine.current is S.scanning


def test_concurrent_requests_keep_a_consistent_chain_of_states(clock: VirtualClock) -> None:
    log = EventLog(clock)
    machine = InstrumentStateMachine(clock, log)
    drive_to(machine, clock, S.scanning)
    start = threading.Barrier(5)
    errors: list[BaseException] = []

    def recording_errors(body):
        def run(*args) -> None:
            start.wait()
            try:
                body(*args)
            except BaseException as error:  # surfaced by the assertion below
                errors.append(error)

        return run

    @recording_errors
    def operator(command_pair: tuple[Command, Command]) -> None:
        for i in range(400):
            machine.request(command_pair[i % 2], source=threading.current_thread().name)

    @recording_errors
    def safety() -> None:
        for _ in range(200):
            machine.enter_fault("watchdog")
            machine.request(C.reset, source="safety")
            machine.request(C.power_on, source="safety")
            machine.complete(S.homing)
            machine.request(C.start_scan, source="safety")
        machine.request(C.estop, source="safety")

    threads = [threading.Thread(target=operator, args=((C.pause, C.resume),)) for _ in range(2)]
    threads += [threading.Thread(target=operator, args=((C.stop_scan, C.start_scan),)) for _ in range(2)]
    threads.append(threading.Thread(target=safety))
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()

    assert errors == []

    changes = log.events(kinds=[EventKind.state])
    assert len(changes) > 100
    chain = [(event.details["from_state"], event.details["to_state"]) for event in changes]
    assert all(previous[1] == following[0] for previous, following in zip(chain, chain[1:]))
    for event in changes:
        from_state, to_state, trigger = (
            S(event.details["from_state"]),
            S(event.details["to_state"]),
            event.details["trigger"],
        )
        if trigger == "complete":
            assert COMPLETES_TO[from_state] is to_state
        elif trigger == "fault":
            assert to_state is S.fault
        else:
            assert TRANSITIONS[from_state][C(trigger)] is to_state
    assert machine.current is S.estop
    assert [event.seq for event in log.events()] == list(range(1, log.last_seq + 1))
