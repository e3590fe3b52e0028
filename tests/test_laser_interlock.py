"""The laser interlock: arming conditions, settling at the offset aim point, expiry, one pulse per arming."""

from __future__ import annotations

import math

import pytest

from engine.clock import VirtualClock
from engine.config import LaserConfig
from engine.events import EventCode, EventKind, EventLog
from engine.instrument_state import Command, InstrumentState, InstrumentStateMachine
from engine.laser_interlock import InterlockDecision, LaserInterlock

TICK_S = 0.005  # the CAN status period at 200 Hz
TARGET_UM = (400.0, -250.0)
AIM_UM = (-600.0, -250.0)  # target minus the default fibre offset (1000, 0) um


@pytest.fixture
def clock() -> VirtualClock:
    return VirtualClock(start_s=50.0)


@pytest.fixture
def log(clock: VirtualClock) -> EventLog:
    return EventLog(clock)


@pytest.fixture
def interlock(clock: VirtualClock, log: EventLog) -> LaserInterlock:
    laser = LaserInterlock(clock, LaserConfig(), log)
    laser.hardware_enable_ok = True
    laser.set_target(TARGET_UM)
    return laser


def hold(interlock: LaserInterlock, clock: VirtualClock, tip_um: tuple[float, float], duration_s: float) -> None:
    """Feed tip readings at the CAN status rate for duration_s of virtual time."""
    for _ in range(round(duration_s / TICK_S)):
        clock.advance(TICK_S)
        interlock.update_position(tip_um, clock.now_s())


def settled(interlock: LaserInterlock, clock: VirtualClock) -> LaserInterlock:
    hold(interlock, clock, (AIM_UM[0] + 3.0, AIM_UM[1] - 2.0), 0.25)
    return interlock


def laser_messages(log: EventLog) -> list[str]:
    return [event.message for event in log.events(kinds=[EventKind.laser])]


def laser_codes(log: EventLog) -> list[EventCode]:
    return [event.code for event in log.events(kinds=[EventKind.laser])]


def test_probe_aim_point_compensates_the_fibre_offset(clock: VirtualClock, log: EventLog) -> None:
    interlock = LaserInterlock(clock, LaserConfig(offset_x_um=1000.0, offset_y_um=-150.0), log)
    assert interlock.probe_position_for_target((400.0, -250.0)) == (-600.0, -100.0)
    interlock.set_target((0.0, 0.0))
    assert interlock.aim_um == (-1000.0, 150.0)
    with pytest.raises(ValueError, match="target_um must be two numbers"):
        interlock.set_target((1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="measured_tip_um must be finite"):
        interlock.update_position((math.nan, 0.0), clock.now_s())


def test_settle_is_checked_against_the_aim_point_not_the_target(interlock: LaserInterlock, clock: VirtualClock) -> None:
    hold(interlock, clock, TARGET_UM, 0.5)
    assert interlock.arm_refusal() == (
        "probe tip is 1000.0 um from the aim point (-600.0, -250.0) um (tolerance 5.0 um)"
    )
    hold(interlock, clock, AIM_UM, 0.5)
    assert interlock.arm_refusal() is None


def test_arm_is_refused_until_settled_for_the_settle_time(
    interlock: LaserInterlock, clock: VirtualClock, log: EventLog
) -> None:
    assert interlock.arm().reason == "no probe tip reading yet"
    hold(interlock, clock, (AIM_UM[0] + 6.0, AIM_UM[1]), 0.5)
    assert "6.0 um from the aim point" in interlock.arm().reason
    hold(interlock, clock, (AIM_UM[0] + 4.0, AIM_UM[1]), 0.1)
    refused = interlock.arm()
    assert not refused.accepted
    assert refused.reason == "probe tip not settled: 0.095 s of the 0.200 s needed"
    hold(interlock, clock, (AIM_UM[0] + 4.0, AIM_UM[1]), 0.105)
    assert interlock.arm() == InterlockDecision(True, None)
    assert interlock.armed
    assert laser_messages(log) == [
        "laser arm refused: no probe tip reading yet",
        "laser arm refused: probe tip is 6.0 um from the aim point (-600.0, -250.0) um (tolerance 5.0 um)",
        "laser arm refused: probe tip not settled: 0.095 s of the 0.200 s needed",
        "laser armed for 20.0 s, target (400.0, -250.0) um",
    ]
    assert laser_codes(log) == [EventCode.laser_arm_refused] * 3 + [EventCode.laser_armed]


def test_arm_is_refused_while_scanning_moving_without_target_or_with_the_interlock_open(
    interlock: LaserInterlock, clock: VirtualClock
) -> None:
    settled(interlock, clock)
    interlock.scanning = True
    assert interlock.arm().reason == "a scan is running"
    interlock.scanning = False
    interlock.moving = True
    assert interlock.arm().reason == "the probe is moving"
    interlock.moving = False
    # motion ended: the settle time starts again from the next reading
    hold(interlock, clock, AIM_UM, 0.1)
    assert interlock.arm().reason.startswith("probe tip not settled")
    hold(interlock, clock, AIM_UM, 0.15)
    interlock.hardware_enable_ok = False
    assert interlock.arm().reason == "hardware enable input is open"
    interlock.hardware_enable_ok = True
    interlock.set_target(None)
    assert interlock.arm().reason == "no target set"
    interlock.set_target(TARGET_UM)
    assert interlock.arm().reason == "no probe tip reading since the target was set"
    settled(interlock, clock)
    assert interlock.arm().accepted
    assert interlock.arm().reason == "already armed (20.0 s left)"


def test_a_stale_tip_reading_refuses_arming_and_disarms(
    interlock: LaserInterlock, clock: VirtualClock, log: EventLog
) -> None:
    settled(interlock, clock)
    clock.advance(0.15)
    assert interlock.arm().reason == "tip position reading is stale (0.150 s old, limit 0.100 s)"
    settled(interlock, clock)
    assert interlock.arm().accepted
    clock.advance(0.11)
    assert not interlock.armed
    assert laser_messages(log)[-1] == "laser disarmed: tip position reading is stale (0.110 s old, limit 0.100 s)"


def test_arming_expires_at_the_arm_timeout(interlock: LaserInterlock, clock: VirtualClock, log: EventLog) -> None:
    settled(interlock, clock)
    armed_at_s = clock.now_s()
    assert interlock.arm().accepted
    hold(interlock, clock, AIM_UM, 19.9)
    assert interlock.armed
    assert interlock.remaining_arm_s() == pytest.approx(0.1, abs=1e-6)
    assert interlock.snapshot().remaining_arm_s == pytest.approx(0.1, abs=1e-6)
    hold(interlock, clock, AIM_UM, 0.1)
    interlock.tick()
    assert not interlock.armed and interlock.remaining_arm_s() == 0.0
    expiries = log.events(codes=[EventCode.laser_arm_expired])
    assert [event.message for event in expiries] == ["laser arming expired after 20.0 s"]
    assert expiries[0].details["expired_at_s"] == pytest.approx(armed_at_s + 20.0)
    assert interlock.fire().reason == "not armed: arm first (one pulse per arming)"


def test_expiry_follows_the_configured_timeout(clock: VirtualClock, log: EventLog) -> None:
    interlock = LaserInterlock(clock, LaserConfig(arm_timeout_s=2.0), log, settle_tolerance_um=1.0, settle_time_s=0.05)
    interlock.hardware_enable_ok = True
    interlock.set_target((1000.0, 0.0))
    hold(interlock, clock, (0.0, 0.5), 0.06)
    assert interlock.arm().accepted
    hold(interlock, clock, (0.0, 0.5), 1.99)
    assert interlock.armed
    hold(interlock, clock, (0.0, 0.5), 0.01)
    assert not interlock.armed


@pytest.mark.parametrize("command", [Command.start_scan, Command.move_to_target, Command.home])
def test_any_motion_command_cancels_arming_and_restarts_the_settle(
    interlock: LaserInterlock, clock: VirtualClock, log: EventLog, command: Command
) -> None:
    settled(interlock, clock)
    assert interlock.arm().accepted
    interlock.on_motion(command.value)
    assert not interlock.armed
    assert laser_messages(log)[-1] == f"laser disarmed: motion command {command.value}"
    clock.advance(TICK_S)
    interlock.update_position(AIM_UM, clock.now_s())
    assert interlock.arm().reason.startswith("probe tip not settled")


def test_armed_laser_disarms_when_conditions_break(
    interlock: LaserInterlock, clock: VirtualClock, log: EventLog
) -> None:
    settled(interlock, clock)
    assert interlock.arm().accepted
    hold(interlock, clock, (AIM_UM[0], AIM_UM[1] + 7.5), TICK_S)
    assert not interlock.armed

    settled(interlock, clock)
    assert interlock.arm().accepted
    interlock.hardware_enable_ok = False
    assert not interlock.armed
    interlock.hardware_enable_ok = True

    settled(interlock, clock)
    assert interlock.arm().accepted
    interlock.set_target((TARGET_UM[0] + 50.0, TARGET_UM[1]))
    assert not interlock.armed

    assert [event.message for event in log.events(codes=[EventCode.laser_disarmed])] == [
        "laser disarmed: probe tip left the aim point (7.5 um from it, tolerance 5.0 um)",
        "laser disarmed: hardware enable input opened",
        "laser disarmed: target changed",
    ]


def test_fire_permits_exactly_one_pulse_per_arming(
    interlock: LaserInterlock, clock: VirtualClock, log: EventLog
) -> None:
    assert interlock.fire().reason == "not armed: arm first (one pulse per arming)"
    settled(interlock, clock)
    assert interlock.arm().accepted
    assert interlock.fire() == InterlockDecision(True, None)
    second = interlock.fire()
    assert not second.accepted and second.reason == "not armed: arm first (one pulse per arming)"
    assert interlock.pulses_permitted == 1 and not interlock.armed

    fired = log.events(codes=[EventCode.laser_fire_permitted])
    assert len(fired) == 1
    assert fired[0].message == "laser fire permitted: one 40 ms pulse at 3.0 W, target (400.0, -250.0) um"
    assert fired[0].details["target_um"] == [400.0, -250.0]
    assert fired[0].details["aim_um"] == [-600.0, -250.0]
    assert fired[0].details["distance_um"] == pytest.approx(math.hypot(3.0, 2.0))

    assert interlock.arm().accepted  # re-arming allows one more
    assert interlock.fire().accepted and interlock.pulses_permitted == 2


def test_estop_and_fault_disarm_at_once_and_latch_until_reset(
    interlock: LaserInterlock, clock: VirtualClock, log: EventLog
) -> None:
    settled(interlock, clock)
    assert interlock.arm().accepted
    interlock.estop()
    assert not interlock.armed
    assert interlock.fire().reason == "not armed: arm first (one pulse per arming)"
    settled(interlock, clock)
    assert interlock.arm().reason == "interlock latched by estop: reset first"
    interlock.fault("motor controller silent")  # the first latch cause is kept
    assert interlock.latched_by == "estop"
    interlock.reset()
    assert interlock.arm().accepted
    interlock.fault("motor controller silent")
    assert interlock.arm().reason == "interlock latched by fault: motor controller silent: reset first"
    assert laser_messages(log)[-4:] == [
        "laser armed for 20.0 s, target (400.0, -250.0) um",
        "laser disarmed: fault: motor controller silent",
        "laser interlock latched by fault: motor controller silent",
        "laser arm refused: interlock latched by fault: motor controller silent: reset first",
    ]
    assert laser_codes(log)[-4:] == [
        EventCode.laser_armed,
        EventCode.laser_disarmed,
        EventCode.laser_interlock_latched,
        EventCode.laser_arm_refused,
    ]
    assert all(event.kind is EventKind.laser for event in log.events())


def test_snapshot_is_what_the_ui_shows(interlock: LaserInterlock, clock: VirtualClock) -> None:
    settled(interlock, clock)
    before = interlock.snapshot()
    assert before.armed is False and before.arm_refusal is None
    assert before.aim_um == (-600.0, -250.0) and before.target_um == (400.0, -250.0)
    assert before.settled_for_s == pytest.approx(0.245)
    wire = before.as_dict()  # what the console reads: every field, points as [x, y]
    assert set(wire) == set(before.__dataclass_fields__) and wire["aim_um"] == [-600.0, -250.0]
    assert interlock.arm().accepted
    clock.advance(0.08)
    after = interlock.snapshot()
    assert after.armed is True
    assert after.remaining_arm_s == pytest.approx(19.92)
    assert after.arm_refusal == "already armed (19.9 s left)"
    assert after.position_age_s == pytest.approx(0.08)
    assert after.distance_um == pytest.approx(math.hypot(3.0, 2.0))


def test_constructor_rejects_impossible_settings(clock: VirtualClock, log: EventLog) -> None:
    with pytest.raises(ValueError, match="settle_tolerance_um must be a positive number"):
        LaserInterlock(clock, LaserConfig(), log, settle_tolerance_um=0.0)
    with pytest.raises(ValueError, match="settle_time_s must be a positive number"):
        LaserInterlock(clock, LaserConfig(), log, settle_time_s=math.nan)


def test_wired_as_the_state_machines_arm_gate(interlock: LaserInterlock, clock: VirtualClock, log: EventLog) -> None:
    machine = InstrumentStateMachine(clock, log)
    machine.set_gate(Command.arm_laser, lambda: interlock.arm().reason)
    machine.on_exit(InstrumentState.laser_armed, lambda transition: interlock.disarm(transition.trigger))
    machine.on_enter(InstrumentState.estop, lambda transition: interlock.estop())
    for command in (Command.connect, Command.power_on):
        machine.request(command)
    machine.complete(InstrumentState.homing)

    hold(interlock, clock, AIM_UM, 0.1)
    refused = machine.request(Command.arm_laser, source="tablet")
    assert refused.reason == "arm_laser refused in ready: probe tip not settled: 0.095 s of the 0.200 s needed"
    assert machine.current is InstrumentState.ready and not interlock.armed

    hold(interlock, clock, AIM_UM, 0.15)
    assert machine.request(Command.arm_laser, source="tablet").accepted
    assert machine.current is InstrumentState.laser_armed and interlock.armed

    machine.request(Command.start_scan, source="tablet")
    assert machine.current is InstrumentState.scanning and not interlock.armed
    assert laser_messages(log)[-1] == "laser disarmed: start_scan"

    machine.request(Command.estop, source="foot_switch")
    assert interlock.latched_by == "estop"
