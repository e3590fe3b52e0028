"""Every motion and routine ends within its deadline (engine.deadlines), on fake devices that stop answering without
raising: a motor that stalls (its readback stays fresh, the tip never arrives) and a camera that stops delivering.

Each test starts the operation, breaks the device, and reads off the fault's cause and time: the fault comes within
the deadline the engine's formula gives (factor x planned + allowance, computed here from the distance and speed),
names what did not end, and latches the laser off with the tip held.
"""

from __future__ import annotations

import numpy as np
import pytest

from engine.events import Event, EventCode, EventKind
from engine.instrument_state import InstrumentState
from engine.motion import move_duration_s
from engine.trajectory import parse_plan
from fake_devices import FakeRig, fake_engine

S = InstrumentState
PERIOD_S = 0.001


@pytest.fixture
def ready() -> FakeRig:
    rig = fake_engine()
    rig.bring_to_ready()
    return rig


@pytest.fixture
def tracking(ready: FakeRig) -> FakeRig:
    """Ready, the pipeline and phi installed, tracking a still image."""
    ready.calibrate()
    engine = ready.engine
    ready.run_until(lambda: engine.estimate is not None and engine.estimate.accepted, 0.1, "a first estimate")
    return ready


def _limit_s(rig: FakeRig, planned_s: float, waits_for_camera: bool = False) -> float:
    """The engine's formula with the grace after it (deadline.late until then); a step that waits for frames also
    gets the time the camera may be late."""
    settings = rig.engine.settings
    camera_s = settings.camera_gone_fault_s if waits_for_camera else 0.0
    return settings.deadline_planned_factor * planned_s + settings.deadline_allowance_s + camera_s + _grace_s(rig)


def _grace_s(rig: FakeRig) -> float:
    return rig.engine.settings.deadline_grace_s


def _events(rig: FakeRig, code: EventCode) -> list[Event]:
    return rig.engine.events.events(codes=[code])


def _move_planned_s(rig: FakeRig, distance_um: float, speed_um_s: float | None = None) -> float:
    settings = rig.engine.settings
    return move_duration_s(distance_um, speed_um_s or settings.approach_speed_um_s) + settings.settle_s


def _fault_within(rig: FakeRig, limit_s: float) -> tuple[str, float]:
    """Advance until the fault; its cause and how long after now it came. Asserts it came within limit_s (plus a
    tick) and that the laser is latched off and the tip held from then on."""
    engine = rig.engine
    took_s = rig.run_until(lambda: engine.state.current is S.fault, limit_s + 0.5, "the fault")
    assert took_s <= limit_s + 3 * PERIOD_S, (took_s, limit_s)
    cause = engine.state.state_snapshot().fault_cause
    assert cause is not None
    assert rig.laser.latched_by == f"fault: {cause}" and engine.interlock.latched_by == f"fault: {cause}"
    t_fault_s = rig.clock.now_s()
    engine.advance(0.05)
    held = rig.analog_out.writes_after(t_fault_s)
    assert len(held) >= 45 and np.all(held[:, 1:] == held[0, 1:])
    return cause, took_s


def _away_from_the_centre(rig: FakeRig, offset_um: tuple[float, float]) -> None:
    rig.engine.move_by(np.array(offset_um), rig.engine.settings.approach_speed_um_s)
    rig.engine.advance(_move_planned_s(rig, float(np.hypot(*offset_um))) + 0.1)
    assert rig.engine.state.current is S.ready


def test_homing_with_a_stalled_motor_faults_at_its_deadline_naming_the_move(ready: FakeRig) -> None:
    _away_from_the_centre(ready, (600.0, 0.0))
    ready.motors.stalled = True
    ready.require(ready.engine.home(source="test"), "home")
    planned_s = _move_planned_s(ready, 600.0)
    limit_s = _limit_s(ready, planned_s)
    cause, took_s = _fault_within(ready, limit_s)
    assert (
        cause
        == f"homing: the move to the workspace centre did not end within {limit_s:.1f} s (planned {planned_s:.1f} s)"
    )
    assert took_s >= limit_s - 2 * PERIOD_S  # not cut short: the move and its settle had all their time
    # Late first, a warning at the deadline itself, then the fault after the grace: a busy computer is not a fault.
    (late,) = _events(ready, EventCode.deadline_late)
    assert late.message.startswith("Homing: the move to the workspace centre is taking longer than planned")
    fault_t_s = ready.engine.events.events(kinds=[EventKind.fault])[-1].t_s
    assert fault_t_s - late.t_s == pytest.approx(_grace_s(ready), abs=3 * PERIOD_S)


def test_homing_that_arrives_is_not_cut_short(ready: FakeRig) -> None:
    _away_from_the_centre(ready, (1500.0, -1500.0))
    ready.require(ready.engine.home(source="test"), "home")
    took_s = ready.run_until(lambda: ready.engine.state.current is S.ready, 10.0, "homing")
    assert took_s == pytest.approx(_move_planned_s(ready, float(np.hypot(1500.0, 1500.0))), abs=3 * PERIOD_S)
    assert ready.engine.deadlines.in_force() == []


def test_an_aiming_move_with_a_stalled_motor_faults_at_the_moves_deadline(tracking: FakeRig) -> None:
    engine = tracking.engine
    laser = engine.config.laser
    x_um, y_um = engine.estimate.position_um
    tracking.require(
        engine.set_target(x_um + laser.offset_x_um + 400.0, y_um + laser.offset_y_um, source="test"), "set"
    )
    tracking.motors.stalled = True
    tracking.require(engine.move_to_target(source="test"), "move to target")
    planned_s = _move_planned_s(tracking, 400.0)
    limit_s = _limit_s(tracking, planned_s)
    cause, _ = _fault_within(tracking, limit_s)
    assert cause == f"laser aim: the move to the target did not end within {limit_s:.1f} s (planned {planned_s:.1f} s)"
    assert not engine.interlock.snapshot().moving  # leaving moving_to_target, however, ends the laser's motion
    assert tracking.laser.fired_at_s == []


def test_a_far_target_the_mosaic_does_not_follow_ends_at_once_instead_of_moving_on(tracking: FakeRig) -> None:
    """The aim's refinement moves again by the error the mosaic still shows (here a still image: the probe never
    appears to move); a move that would leave the workspace ends the aim, which once sat in moving_to_target for
    tens of seconds."""
    engine = tracking.engine
    laser = engine.config.laser
    x_um, y_um = engine.estimate.position_um
    tracking.require(
        engine.set_target(x_um + laser.offset_x_um + 1500.0, y_um + laser.offset_y_um, source="test"), "set"
    )
    tracking.require(engine.move_to_target(source="test"), "move to target")
    cause, took_s = _fault_within(tracking, _limit_s(tracking, _move_planned_s(tracking, 1500.0)))
    assert cause.startswith("laser aim: after move 1, the target") and "out of the laser's reach" in cause, cause
    assert took_s < _move_planned_s(tracking, 1500.0) + 0.1


def test_a_scans_approach_with_a_stalled_motor_faults_at_its_deadline(tracking: FakeRig) -> None:
    engine = tracking.engine
    plan = parse_plan({"pattern": "spiral", "diameter_um": 300.0, "centre_x_um": 800.0, "centre_y_um": 0.0})
    tracking.motors.stalled = True
    decision, record = engine.start_scan(plan, source="test")
    tracking.require(decision, "scan")
    planned_s = _move_planned_s(tracking, 800.0)
    limit_s = _limit_s(tracking, planned_s)
    cause, _ = _fault_within(tracking, limit_s)
    assert cause == (
        f"scan {record.scan_id}: the approach to its start point did not end within {limit_s:.1f} s "
        f"(planned {planned_s:.1f} s)"
    )
    assert record.status.value == "faulted"


def test_a_scan_whose_camera_stops_delivering_warns_at_the_frames_deadline_and_faults_when_gone(
    tracking: FakeRig,
) -> None:
    engine = tracking.engine
    plan = parse_plan({"pattern": "spiral", "diameter_um": 1000.0, "speed_um_s": 100.0})  # ~40 s
    decision, record = engine.start_scan(plan, source="test")
    tracking.require(decision, "scan")
    tracking.run_until(lambda: record.status.value == "running", 2.0, "the approach")
    tracking.camera.paused = True
    late_s = _limit_s(tracking, 1.0 / engine.config.active_probe.fps) - _grace_s(tracking)
    took_s = tracking.run_until(lambda: bool(_events(tracking, EventCode.camera_late)), late_s + 0.5, "the warning")
    assert late_s - 0.05 <= took_s <= late_s + 3 * PERIOD_S, (took_s, late_s)
    assert engine.state.current is S.scanning  # late is a warning: the scan goes on, on the kinematics
    gone_s = engine.settings.camera_gone_fault_s
    cause, _ = _fault_within(tracking, gone_s - took_s)
    assert cause.startswith(f"camera: no frame for {gone_s:.1f} s in scanning (planned one every 8 ms"), cause
    assert len(_events(tracking, EventCode.camera_late)) == 1


def test_a_camera_late_for_two_seconds_in_a_scan_is_a_warning_and_the_scan_completes(tracking: FakeRig) -> None:
    engine = tracking.engine
    plan = parse_plan({"pattern": "spiral", "diameter_um": 300.0, "speed_um_s": 100.0})
    decision, record = engine.start_scan(plan, source="test")
    tracking.require(decision, "scan")
    tracking.run_until(lambda: record.status.value == "running", 2.0, "the approach")
    tracking.camera.paused = True
    engine.advance(2.0)
    tracking.camera.paused = False
    tracking.run_until(lambda: engine.state.current is S.ready, 30.0, "the scan")
    assert record.status.value == "completed"
    assert len(_events(tracking, EventCode.camera_late)) == 1
    assert len(_events(tracking, EventCode.camera_on_time)) == 1


def test_a_scan_that_runs_its_course_is_not_cut_short_and_leaves_no_deadline(tracking: FakeRig) -> None:
    engine = tracking.engine
    decision, record = engine.start_scan(parse_plan({"pattern": "spiral", "diameter_um": 300.0}), source="test")
    tracking.require(decision, "scan")
    tracking.run_until(lambda: record.status.value == "running", 2.0, "the approach")
    tracking.require(engine.pause(source="test"), "pause")
    engine.advance(5.0)  # paused waits for the surgeon, with no deadline
    assert engine.state.current is S.paused and engine.deadlines.in_force() == []
    tracking.require(engine.resume(source="test"), "resume")
    tracking.run_until(lambda: engine.state.current is S.ready, 10.0, "the scan")
    assert record.status.value == "completed" and engine.deadlines.in_force() == []


def test_a_darkfield_whose_frames_come_too_slowly_faults_at_its_deadline() -> None:
    rig = fake_engine(fps=1.25)  # a frame every 0.8 s: on time frame by frame, 12.8 s for the darkfield's 16
    rig.bring_to_ready()
    engine = rig.engine
    rig.require(engine.capture_background(source="test"), "darkfield")
    frames = engine.settings.background_frames
    planned_s = frames / engine.config.active_probe.fps
    limit_s = _limit_s(rig, planned_s, waits_for_camera=True)
    cause, _ = _fault_within(rig, limit_s)
    assert cause == (
        f"darkfield background: its {frames} frames did not end within {limit_s:.1f} s (planned {planned_s:.1f} s)"
    )


def test_a_darkfield_whose_camera_stops_faults_naming_the_camera(ready: FakeRig) -> None:
    ready.camera.paused = True
    ready.require(ready.engine.capture_background(source="test"), "darkfield")
    gone_s = ready.engine.settings.camera_gone_fault_s
    cause, _ = _fault_within(ready, gone_s)
    assert cause.startswith(f"camera: no frame for {gone_s:.1f} s in calibrating"), cause
    assert len(_events(ready, EventCode.camera_late)) == 1


def test_a_phi_leg_with_a_stalled_motor_faults_at_the_legs_deadline(tracking: FakeRig) -> None:
    engine = tracking.engine
    tracking.motors.stalled = True
    tracking.require(engine.calibrate_phi(source="test"), "phi")
    settings = engine.settings
    planned_s = _move_planned_s(tracking, settings.calibration_scan_um / 2.0, settings.calibration_scan_speed_um_s)
    limit_s = _limit_s(tracking, planned_s, waits_for_camera=True)
    cause, _ = _fault_within(tracking, limit_s)
    legs = 3 * settings.calibration_directions
    assert cause == (
        f"phi calibration: leg 1 of {legs} (the move, its settle and a frame at rest) did not end within "
        f"{limit_s:.1f} s (planned {planned_s:.1f} s)"
    )
    assert not engine.events.events(codes=[EventCode.phi_calibrated])


def test_a_pulse_ends_within_its_deadline_and_leaves_none(tracking: FakeRig) -> None:
    engine = tracking.engine
    laser = engine.config.laser
    x_um, y_um = engine.estimate.position_um
    tracking.require(engine.set_target(x_um + laser.offset_x_um, y_um + laser.offset_y_um, source="test"), "set")
    tracking.require(engine.move_to_target(source="test"), "move")
    tracking.run_until(lambda: engine.state.current is S.ready, 3.0, "aiming")
    tracking.run_until(lambda: engine.interlock.arm_refusal() is None, 1.0, "settling")
    tracking.require(engine.arm_laser(source="test"), "arm")
    tracking.require(engine.fire_laser(source="test"), "fire")
    [deadline] = engine.deadlines.in_force()
    assert deadline.what == "laser pulse" and deadline.limit_s + deadline.grace_s == pytest.approx(
        _limit_s(tracking, laser.pulse_ms / 1e3)
    )
    tracking.run_until(lambda: engine.state.current is S.ready, 1.0, "the pulse")
    assert engine.deadlines.in_force() == []
