"""The engine's life cycle on the simulated instrument: refusals in every state, e-stop, driver faults, pause/resume.

A bare engine on fake devices (tests.fake_devices, not yet connected) walks the first states; a calibrated session
(endoscan.procedures, VirtualClock, fixed seed) the others. The session's analog output and camera are wrapped
(tests.engine_sessions) to record the voltages written and to fail on demand; the engine sees only the device
interfaces.
"""

from __future__ import annotations

import numpy as np
import pytest

from endoscan.procedures import open_session
from endoscan.session import InstrumentSession
from engine.events import EventKind
from engine.instrument_state import InstrumentState
from engine.scan_record import ScanStatus
from engine_sessions import (
    FailingCamera,
    RecordingAnalogOut,
    assert_refused_naming_state,
    recover,
    run_until_running,
    snapshot,
    spiral,
)
from fake_devices import fake_engine
from sim_recordings import sim_config

S = InstrumentState
SMALL_SCAN_UM = 400.0


@pytest.fixture(scope="module")
def session() -> InstrumentSession:
    session = open_session(sim_config(phantom="cells", seed=3))
    devices = session.engine.devices
    devices.analog_out = RecordingAnalogOut(devices.analog_out)
    devices.camera = FailingCamera(devices.camera)
    yield session
    session.close()


@pytest.fixture
def ready(session: InstrumentSession) -> InstrumentSession:
    session.engine.devices.analog_out.fail_with = None
    session.engine.devices.camera.fail_with = None
    recover(session)
    return session


def _refusals(session: InstrumentSession, state: InstrumentState, commands) -> None:
    """Each command must be refused naming the state, and leave state, desired state and scan as they were."""
    for name, command in commands:
        before = snapshot(session)
        decision = command()
        decision = decision[0] if isinstance(decision, tuple) else decision
        assert_refused_naming_state(decision, state)
        assert snapshot(session) == before, name


# ----------------------------------------------------------------------------------------------- refusals


def test_commands_the_table_forbids_are_refused_before_calibration() -> None:
    engine = fake_engine(sim_config(phantom="cells", seed=3)).engine  # the devices only have to answer
    session = InstrumentSession(engine, engine.clock, realtime=False)
    plan = spiral(SMALL_SCAN_UM)
    common = [
        ("start_scan", lambda: engine.start_scan(plan)),
        ("pause", engine.pause),
        ("resume", engine.resume),
        ("arm", engine.arm_laser),
        ("fire", engine.fire_laser),
        ("reset", engine.reset),
    ]
    _refusals(session, S.disconnected, common + [("power_on", engine.power_on), ("home", engine.home)])
    session.require(engine.connect(), "connect")
    _refusals(session, S.idle, common + [("connect", engine.connect), ("home", engine.home)])
    session.require(engine.power_on(), "power on")
    _refusals(
        session,
        S.homing,
        common + [("disconnect", engine.disconnect), ("power_on", engine.power_on), ("stop_scan", engine.stop_scan)],
    )
    session.wait(session.ready, 10.0, "homing")
    _refusals(
        session,
        S.ready,
        [
            ("pause", engine.pause),
            ("resume", engine.resume),
            ("fire", engine.fire_laser),
            ("disarm", engine.disarm_laser),
            ("connect", engine.connect),
            ("reset", engine.reset),
            ("stop_scan", engine.stop_scan),
        ],
    )
    # ready, but not calibrated: the gate says what is missing.
    decision, record = engine.start_scan(plan)
    assert not decision.accepted and record is None and "background" in decision.reason


def test_commands_the_table_forbids_are_refused_while_calibrating(ready: InstrumentSession) -> None:
    engine = ready.engine
    ready.require(engine.calibrate_phi(source="test"), "calibrate")
    plan = spiral(SMALL_SCAN_UM)
    _refusals(
        ready,
        S.calibrating,
        [
            ("start_scan", lambda: engine.start_scan(plan)),
            ("pause", engine.pause),
            ("arm", engine.arm_laser),
            ("home", engine.home),
            ("move_to_target", engine.move_to_target),
            ("reset", engine.reset),
        ],
    )
    ready.wait(ready.ready, 30.0, "phi calibration")


def test_commands_the_table_forbids_are_refused_while_scanning_and_paused(ready: InstrumentSession) -> None:
    engine = ready.engine
    record = run_until_running(ready, spiral(SMALL_SCAN_UM))
    plan = spiral(SMALL_SCAN_UM)
    in_scan = [
        ("start_scan", lambda: engine.start_scan(plan)),
        ("arm", engine.arm_laser),
        ("fire", engine.fire_laser),
        ("home", engine.home),
        ("calibrate", engine.calibrate_phi),
        ("move_to_target", engine.move_to_target),
        ("reset", engine.reset),
    ]
    _refusals(ready, S.scanning, in_scan + [("resume", engine.resume)])
    ready.require(engine.pause(), "pause")
    _refusals(ready, S.paused, in_scan + [("pause", engine.pause)])
    assert record.status is ScanStatus.paused
    ready.require(engine.abort_scan(), "abort")
    assert record.status is ScanStatus.aborted


def test_commands_the_table_forbids_are_refused_while_moving_and_armed(ready: InstrumentSession) -> None:
    engine = ready.engine
    x0, y0, x1, y1 = engine.scans[-1].mosaic.bounds_um()
    ready.require(engine.set_target((x0 + x1) / 2.0, (y0 + y1) / 2.0), "set target")
    ready.require(engine.move_to_target(), "move to target")
    plan = spiral(SMALL_SCAN_UM)
    forbidden = [
        ("start_scan", lambda: engine.start_scan(plan)),
        ("pause", engine.pause),
        ("fire", engine.fire_laser),
        ("calibrate", engine.calibrate_phi),
        ("reset", engine.reset),
    ]
    _refusals(ready, S.moving_to_target, forbidden + [("arm", engine.arm_laser), ("home", engine.home)])
    ready.wait(ready.ready, 20.0, "move to target")
    ready.wait(lambda: engine.interlock.arm_refusal() is None, 2.0, "settling")
    ready.require(engine.arm_laser(), "arm")
    _refusals(
        ready,
        S.laser_armed,
        [
            ("pause", engine.pause),
            ("resume", engine.resume),
            ("arm", engine.arm_laser),
            ("stop_scan", engine.stop_scan),
            ("reset", engine.reset),
        ],
    )
    assert engine.interlock.armed
    ready.require(engine.disarm_laser(), "disarm")


def test_a_plan_leaving_the_workspace_is_refused_naming_the_first_offending_point(ready: InstrumentSession) -> None:
    engine = ready.engine
    half_width_x_um = engine.config.workspace.half_width_x_um
    before = snapshot(ready)
    decision, record = engine.start_scan(spiral(SMALL_SCAN_UM, centre_x_um=half_width_x_um))
    assert not decision.accepted and record is None
    assert "invalid plan" in decision.reason and "workspace" in decision.reason, decision.reason
    assert "point" in decision.reason, decision.reason
    assert snapshot(ready) == before


# -------------------------------------------------------------------------------------------- e-stop, fault


def test_estop_during_a_scan_holds_the_output_and_keeps_the_partial_mosaic(ready: InstrumentSession) -> None:
    engine = ready.engine
    analog_out = engine.devices.analog_out
    record = run_until_running(ready, spiral(SMALL_SCAN_UM))
    engine.advance(0.5)
    moving = analog_out.writes_after(engine.clock.now_s() - 0.05)
    assert np.ptp(moving[:, 1:], axis=0).max() > 0.0  # the scan was moving the output
    t_estop_s = engine.clock.now_s()
    ready.require(engine.estop(), "estop")
    engine.advance(0.5)
    after = analog_out.writes_after(t_estop_s)
    assert len(after) >= 490
    # From the first tick after the e-stop every write equals the one before.
    assert np.all(np.diff(after[:, 1:], axis=0) == 0.0)
    assert engine.state.current is S.estop
    assert not engine.interlock.armed and engine.interlock.latched_by == "estop"
    assert record.status is ScanStatus.aborted
    assert record.mosaic.coverage_mm2 > 0.05 and len(record.estimates) > 30
    decision, _ = engine.start_scan(spiral(SMALL_SCAN_UM))
    assert_refused_naming_state(decision, S.estop)
    assert_refused_naming_state(engine.power_on(), S.estop)
    ready.require(engine.reset(), "reset")
    assert engine.state.current is S.idle


@pytest.mark.parametrize("device", ["analog_out", "camera"])
def test_a_driver_fault_mid_scan_holds_the_motors_and_keeps_the_partial_mosaic(
    ready: InstrumentSession, device: str
) -> None:
    engine = ready.engine
    analog_out = engine.devices.analog_out
    record = run_until_running(ready, spiral(SMALL_SCAN_UM))
    engine.advance(0.5)
    getattr(engine.devices, device).fail_with = f"{device} unplugged"
    t_fail_s = engine.clock.now_s()
    engine.advance(0.3)
    assert engine.state.current is S.fault
    cause = engine.state.state_snapshot().fault_cause
    assert f"{device} unplugged" in cause
    faults = engine.events.events(kinds=[EventKind.fault], t_from_s=t_fail_s)
    assert any(f"{device} unplugged" in event.details["cause"] for event in faults), faults
    assert record.status is ScanStatus.faulted
    assert record.mosaic.coverage_mm2 > 0.05 and len(record.estimates) > 30
    assert not engine.interlock.armed and engine.interlock.latched_by.startswith("fault")
    held = analog_out.writes_after(t_fail_s + 0.002)
    if device == "analog_out":
        assert len(held) == 0  # the failing output takes no more writes; the axes hold their last value
    else:
        assert len(held) >= 290 and np.all(np.diff(held[:, 1:], axis=0) == 0.0)
    assert_refused_naming_state(engine.resume(), S.fault)


# ---------------------------------------------------------------------------------------------- pause, stop


def test_pause_freezes_scan_time_and_resume_continues_where_it_stopped(ready: InstrumentSession) -> None:
    engine = ready.engine
    record = run_until_running(ready, spiral(SMALL_SCAN_UM))
    engine.advance(0.6)
    ready.require(engine.pause(), "pause")
    t_paused_s = engine.clock.now_s()
    engine.advance(1.0)
    assert engine.state.current is S.paused
    samples = record.sample_array()
    # While paused no scan samples are recorded and the planned setpoint stays where it was.
    assert samples[-1, 0] <= t_paused_s + 0.0015
    last_planned = samples[-1, 1:3].copy()
    # The commanded output (planned setpoint + the servo's correction, frozen while paused) stays constant.
    paused_writes = engine.devices.analog_out.writes_after(t_paused_s + 0.002)
    assert len(paused_writes) >= 990 and np.all(np.diff(paused_writes[:, 1:], axis=0) == 0.0)
    ready.require(engine.resume(), "resume")
    paused_for_s = engine.clock.now_s() - t_paused_s
    engine.advance(0.1)
    resumed = record.sample_array()[len(samples) :]
    # The first planned point after resuming is one tick on from the last before pausing (1 mm/s: 1 um per tick).
    step_um = float(np.hypot(*(resumed[0, 1:3] - last_planned)))
    assert step_um < 2.0, step_um
    duration_s = record.figures.duration_s
    ready.wait(lambda: record.finished, duration_s + 5.0, "scan end")
    assert record.status is ScanStatus.completed
    assert record.t_ended_s - record.t_started_s == pytest.approx(duration_s + paused_for_s, abs=0.005)


def test_stop_ends_the_scan_keeping_its_result(ready: InstrumentSession) -> None:
    engine = ready.engine
    record = run_until_running(ready, spiral(SMALL_SCAN_UM))
    engine.advance(0.6)
    ready.require(engine.stop_scan(), "stop")
    assert engine.state.current is S.ready
    assert record.status is ScanStatus.stopped
    assert record.mosaic.coverage_mm2 > 0.05 and len(record.samples) >= 590
    assert engine.scans[-1] is record
