"""The engine on fake devices (tests.fake_devices): bring-up gates, driver faults, the laser interlock and e-stop.

What is tested here is the engine's own logic, with devices that do exactly what they are told: the motors' encoders
report the set-values at once, the camera shows a still image, the laser notes its pulses. Each test reads the
numbers off the devices' records (every analog write with its time, every pulse with its time, every motor command).
"""

from __future__ import annotations

import numpy as np
import pytest

from engine.events import EventCode, EventKind
from engine.instrument_state import InstrumentState
from engine.trajectory import parse_plan
from fake_devices import FakeRig, bundle_images, fake_engine

S = InstrumentState
PERIOD_S = 0.001  # the shipped configuration's 1 kHz control loop


@pytest.fixture
def rig() -> FakeRig:
    return fake_engine()


@pytest.fixture
def ready(rig: FakeRig) -> FakeRig:
    rig.bring_to_ready()
    return rig


@pytest.fixture
def aimed(ready: FakeRig) -> FakeRig:
    """Tracking a still image, the laser aimed where the fibre points already, settled: arming is allowed."""
    engine = ready.engine
    x_um, y_um = _tracking_target_under_the_fibre(ready)
    ready.require(engine.set_target(x_um, y_um, source="test"), "set target")
    ready.require(engine.move_to_target(source="test"), "move to target")
    ready.run_until(lambda: engine.state.current is S.ready, 2.0, "aiming")
    ready.run_until(lambda: engine.interlock.arm_refusal() is None, 1.0, "settling on the aim point")
    return ready


def _tracking_target_under_the_fibre(rig: FakeRig) -> tuple[float, float]:
    """Calibrated and tracking a still image; the target that puts the fibre where it points already."""
    engine = rig.engine
    rig.calibrate()
    rig.run_until(lambda: engine.estimate is not None and engine.estimate.accepted, 0.1, "a first estimate")
    return _target_under_the_fibre(rig)


def _target_under_the_fibre(rig: FakeRig) -> tuple[float, float]:
    """The mosaic point the laser fibre is over now (phi 0, scale 1: the fibre's offset is the same in both frames)."""
    laser = rig.engine.config.laser
    x_um, y_um = rig.engine.estimate.position_um
    return x_um + laser.offset_x_um, y_um + laser.offset_y_um


def _fault_cause(rig: FakeRig) -> str | None:
    return rig.engine.state.state_snapshot().fault_cause


# ------------------------------------------------------------------------------------------ bring-up and gates


def test_connect_zeroes_the_encoders_and_power_on_homes_to_ready_after_the_settle_time(rig: FakeRig) -> None:
    engine = rig.engine
    rig.require(engine.connect(source="test"), "connect")
    assert rig.motors.calls == ["home"] and not rig.motors.powered
    rig.require(engine.power_on(source="test"), "power on")
    assert rig.motors.calls == ["home", "power_on"] and rig.motors.powered
    took_s = rig.run_until(lambda: engine.state.current is S.ready, 1.0, "homing")
    # Already at the centre: the move to it is one tick long, then the settle time (0.25 s) passes.
    assert took_s == pytest.approx(engine.settings.settle_s, abs=3 * PERIOD_S)
    writes = np.array(rig.analog_out.writes)
    assert len(writes) >= 250 and np.allclose(writes[:, 0], PERIOD_S * np.arange(len(writes)))  # one per tick
    assert np.abs(writes[:, 1:]).max() < 1e-9  # the centre of the workspace is 0 V on both axes


def test_power_on_the_drives_refuse_is_refused_naming_them_and_switches_the_other_one_off(rig: FakeRig) -> None:
    engine = rig.engine
    rig.require(engine.connect(source="test"), "connect")
    rig.motors.refuse["power_on"] = "node 1 (x axis): drive is in FAULT"
    decision = engine.power_on(source="test")
    assert not decision.accepted
    assert decision.reason.endswith("motors: power on failed: node 1 (x axis): drive is in FAULT"), decision.reason
    assert engine.state.current is S.idle
    assert rig.motors.calls == ["home", "power_on", "power_off"]
    del rig.motors.refuse["power_on"]
    rig.require(engine.power_on(source="test"), "power on again")
    rig.run_until(lambda: engine.state.current is S.ready, 1.0, "homing")


def test_connect_is_refused_when_the_encoders_cannot_be_zeroed(rig: FakeRig) -> None:
    rig.motors.refuse["home"] = "node 2 (y axis): no SDO answer within 0.3 s"
    decision = rig.engine.connect(source="test")
    assert not decision.accepted
    assert "motors: zeroing the encoders failed: node 2 (y axis): no SDO answer within 0.3 s" in decision.reason
    assert rig.engine.state.current is S.disconnected


def test_a_reported_motor_fault_faults_once_and_reset_needs_the_drives_to_reset(ready: FakeRig) -> None:
    engine = ready.engine
    ready.motors.report_fault("node 2 (y axis): EMCY 0x8611 following error")
    took_s = ready.run_until(lambda: engine.state.current is S.fault, 0.1, "the fault")
    assert took_s <= engine.settings.readback_every_ticks * PERIOD_S + 1e-9  # read back every 5 ticks
    assert _fault_cause(ready) == "motion drivers: node 2 (y axis): EMCY 0x8611 following error"
    ready.motors.refuse["reset_fault"] = "node 2 (y axis): fault reset not confirmed"
    decision = engine.reset(source="test")
    assert not decision.accepted and "motors: fault reset failed: node 2 (y axis)" in decision.reason
    assert engine.state.current is S.fault
    del ready.motors.refuse["reset_fault"]
    ready.require(engine.reset(source="test"), "reset")
    assert engine.state.current is S.idle
    assert ready.motors.calls[-3:] == ["reset_fault", "reset_fault", "power_off"]
    # The fault was reported once: the readback is good again, and the instrument comes back.
    ready.require(engine.power_on(source="test"), "power on")
    ready.run_until(lambda: engine.state.current is S.ready, 1.0, "homing")
    engine.advance(0.1)
    assert engine.state.current is S.ready


def test_a_power_off_the_drives_do_not_confirm_faults_the_engine(ready: FakeRig) -> None:
    ready.motors.refuse["power_off"] = "node 1 (x axis): still in Operation Enabled"
    ready.require(ready.engine.power_off(source="test"), "power off")
    assert ready.engine.state.current is S.fault
    assert _fault_cause(ready) == "motors: power off failed: node 1 (x axis): still in Operation Enabled"


def test_a_scan_is_refused_until_the_background_and_phi_are_known(ready: FakeRig) -> None:
    engine = ready.engine
    plan = parse_plan({"pattern": "spiral", "diameter_um": 400.0, "speed_um_s": 1000.0})
    decision, record = engine.start_scan(plan, source="test")
    assert not decision.accepted and record is None
    assert decision.reason.endswith("capture the darkfield background first")
    darkfield, _ = bundle_images(ready.camera.shape_px)
    engine.install_pipeline(darkfield)
    decision, record = engine.start_scan(plan, source="test")
    assert not decision.accepted and record is None and decision.reason.endswith("calibrate phi first")
    assert engine.state.current is S.ready and engine.scans == []


# ------------------------------------------------------------------------------------------------ driver faults


def _break_camera(rig: FakeRig) -> None:
    rig.camera.fail_with = "camera unplugged"


def _break_analog_out(rig: FakeRig) -> None:
    rig.analog_out.fail_with = "DAQ not responding"


def _stale_readback(rig: FakeRig) -> None:
    rig.motors.stale_with = "node 2 (y axis): no position readback for 25 ms"


def _break_enable_input(rig: FakeRig) -> None:
    rig.laser.enable_fails_with = "enable input unreadable"


@pytest.mark.parametrize(
    ("breaks", "cause", "within_ticks"),
    [
        (_break_camera, "camera: camera unplugged", 1),
        (_break_analog_out, "motion drivers: DAQ not responding", 1),
        (_stale_readback, "motion drivers: node 2 (y axis): no position readback for 25 ms", 5),
        (_break_enable_input, "laser: enable input unreadable", 1),
    ],
    ids=["camera", "analog_out", "motor_readback", "laser_enable_input"],
)
def test_a_driver_that_raises_faults_the_engine_at_its_next_use_and_the_output_holds(
    ready: FakeRig, breaks, cause: str, within_ticks: int
) -> None:
    engine = ready.engine
    engine.advance(0.1)
    t_broken_s = ready.clock.now_s()
    breaks(ready)
    engine.advance(0.05)
    assert engine.state.current is S.fault
    assert _fault_cause(ready) == cause
    faults = engine.events.events(kinds=[EventKind.fault], t_from_s=t_broken_s)
    assert faults and cause in faults[0].message
    assert faults[0].t_s - t_broken_s <= within_ticks * PERIOD_S + 1e-9
    assert engine.interlock.latched_by == f"fault: {cause}"
    held = ready.analog_out.writes_after(faults[0].t_s)
    if breaks is _break_analog_out:
        assert len(held) == 0  # the failing output takes no writes: the axes keep their last value
    else:
        assert len(held) >= 45 and np.all(held[:, 1:] == held[0, 1:])


# ---------------------------------------------------------------------------------------------- laser interlock


def test_arming_is_refused_with_the_enable_input_open_then_without_a_target(ready: FakeRig) -> None:
    engine = ready.engine
    ready.laser.enable_ok = False
    engine.advance(PERIOD_S)  # the engine reads the enable input every tick
    decision = engine.arm_laser(source="test")
    assert not decision.accepted and decision.reason.endswith("hardware enable input is open"), decision.reason
    ready.laser.enable_ok = True
    engine.advance(PERIOD_S)
    decision = engine.arm_laser(source="test")
    assert not decision.accepted and decision.reason.endswith("no target set"), decision.reason
    assert engine.state.current is S.ready and ready.laser.fired_at_s == []


def test_one_pulse_per_arming_at_the_engines_time_and_the_state_reads_firing_for_the_pulse(aimed: FakeRig) -> None:
    engine = aimed.engine
    aimed.require(engine.arm_laser(source="test"), "arm")
    t_fire_s = aimed.clock.now_s()
    aimed.require(engine.fire_laser(source="test"), "fire")
    assert aimed.laser.fired_at_s == [t_fire_s]
    assert engine.state.current is S.firing and not engine.interlock.armed
    pulse_s = engine.config.laser.pulse_ms / 1000.0
    took_s = aimed.run_until(lambda: engine.state.current is S.ready, 1.0, "the pulse's end")
    # Ready at the first tick at or after the pulse's end, seen one step later.
    assert pulse_s <= took_s <= pulse_s + 2 * PERIOD_S + 1e-9
    decision = engine.fire_laser(source="test")
    assert not decision.accepted and "ready" in decision.reason
    assert aimed.laser.fired_at_s == [t_fire_s] and engine.interlock.pulses_permitted == 1


def test_the_enable_input_opening_disarms_within_a_tick_and_leaves_laser_armed(aimed: FakeRig) -> None:
    engine = aimed.engine
    aimed.require(engine.arm_laser(source="test"), "arm")
    engine.advance(0.1)
    assert engine.state.current is S.laser_armed
    t_opened_s = aimed.clock.now_s()
    aimed.laser.enable_ok = False
    engine.advance(2 * PERIOD_S)
    assert engine.state.current is S.ready and not engine.interlock.armed
    disarmed = [
        event
        for event in engine.events.events(codes=[EventCode.laser_disarmed], t_from_s=t_opened_s)
        if event.details["reason"] == "hardware enable input opened"
    ]
    assert len(disarmed) == 1 and disarmed[0].t_s - t_opened_s <= PERIOD_S + 1e-9
    assert aimed.laser.fired_at_s == []


def test_a_laser_that_fails_to_fire_faults_the_engine(aimed: FakeRig) -> None:
    engine = aimed.engine
    aimed.laser.fail_with = "laser controller not answering"
    aimed.require(engine.arm_laser(source="test"), "arm")
    engine.fire_laser(source="test")
    assert engine.state.current is S.fault
    assert _fault_cause(aimed) == "laser: laser controller not answering"
    assert aimed.laser.fired_at_s == [] and engine.interlock.latched_by.startswith("fault")


def test_a_drive_fault_since_the_ticks_readback_refuses_the_pulse_and_faults(aimed: FakeRig) -> None:
    """The fire takes a tip reading of its own: a controller that faulted after the tick's readback (its axis
    unpowered, the preloaded tube free to spring back) is found before the pulse, not at the next readback."""
    engine = aimed.engine
    aimed.require(engine.arm_laser(source="test"), "arm")
    aimed.motors.report_fault("node 1 (x axis): EMCY 0x8611 following error")
    decision = engine.fire_laser(source="test")
    assert not decision.accepted
    assert decision.reason.endswith(
        "no tip reading at the pulse: motion drivers: node 1 (x axis): EMCY 0x8611 following error"
    ), decision.reason
    assert engine.state.current is S.fault and aimed.laser.fired_at_s == []
    assert _fault_cause(aimed) == "motion drivers: node 1 (x axis): EMCY 0x8611 following error"


def test_an_aborted_aim_leaves_the_laser_free_to_arm_once_settled(ready: FakeRig) -> None:
    engine = ready.engine
    x_um, y_um = _tracking_target_under_the_fibre(ready)
    ready.require(engine.set_target(x_um, y_um, source="test"), "set target")
    ready.require(engine.move_to_target(source="test"), "move to target")
    ready.require(engine.abort_scan(source="test"), "abort the aim")
    engine.advance(0.5)
    refusal = engine.interlock.arm_refusal()
    assert refusal is None or "moving" not in refusal, refusal


# ------------------------------------------------------------------------------------- the laser's fault policy


def test_every_control_tick_feeds_the_lasers_watchdog_at_its_time(ready: FakeRig) -> None:
    engine = ready.engine
    t0_s = ready.clock.now_s()
    fed_before = len(ready.laser.fed_at_s)
    engine.advance(10 * PERIOD_S)
    fed = ready.laser.fed_at_s[fed_before:]
    # One feed per tick, each at its tick's time.
    assert len(fed) == 10 and np.diff(fed) == pytest.approx([PERIOD_S] * 9, abs=1e-9)
    assert abs(fed[0] - t0_s) <= PERIOD_S + 1e-9


def test_estop_during_a_pulse_drops_the_trigger_and_latches_the_laser_until_reset(aimed: FakeRig) -> None:
    engine = aimed.engine
    aimed.require(engine.arm_laser(source="test"), "arm")
    aimed.require(engine.fire_laser(source="test"), "fire")
    assert engine.state.current is S.firing
    aimed.require(engine.estop(source="test"), "estop")
    assert aimed.laser.shut_offs == ["e-stop"] and aimed.laser.latched_by == "e-stop"
    [event] = engine.events.events(codes=[EventCode.laser_shut_off])
    assert event.details["reason"] == "e-stop"
    engine.advance(0.1)  # latched by the engine's own shut-off: not a fault of its own
    assert engine.state.current is S.estop and aimed.laser.rearms == 0
    aimed.require(engine.reset(source="test"), "reset")
    assert aimed.laser.rearms == 1 and aimed.laser.latched_by is None
    assert len(aimed.laser.fired_at_s) == 1


def test_any_fault_drops_the_trigger_and_latches_the_laser_naming_the_fault(ready: FakeRig) -> None:
    ready.analog_out.fail_with = "card removed"
    ready.engine.advance(PERIOD_S)
    assert ready.engine.state.current is S.fault
    assert ready.laser.shut_offs == ["fault: motion drivers: card removed"]
    ready.analog_out.fail_with = None
    ready.engine.advance(0.1)
    assert ready.laser.shut_offs == ["fault: motion drivers: card removed"]


WATCHDOG_LATE = "the trigger's watchdog expired: no keep-alive for 100 ms"


def test_a_watchdog_that_held_an_idle_laser_off_is_a_warning_and_the_laser_is_available_again(
    ready: FakeRig,
) -> None:
    """A busy computer feeds the watchdog late: the hardware held the laser off, the instrument goes on."""
    engine = ready.engine
    ready.laser.watchdog_latch = WATCHDOG_LATE
    engine.advance(PERIOD_S)
    assert engine.state.current is S.ready and ready.laser.rearms == 1 and ready.laser.watchdog_latch is None
    late = [event for event in engine.events.events() if event.code is EventCode.laser_watchdog_late]
    assert len(late) == 1 and late[0].details == {"reason": WATCHDOG_LATE, "was_armed": False}
    assert late[0].message.endswith("(a busy computer). It is available again.")
    assert ready.laser.shut_offs == []


def test_a_watchdog_that_held_an_armed_laser_off_disarms_it(aimed: FakeRig) -> None:
    engine = aimed.engine
    aimed.require(engine.arm_laser(source="test"), "arm")
    engine.advance(0.1)
    assert engine.state.current is S.laser_armed
    aimed.laser.watchdog_latch = WATCHDOG_LATE
    engine.advance(2 * PERIOD_S)
    assert engine.state.current is S.ready and not engine.interlock.armed
    late = [event for event in engine.events.events() if event.code is EventCode.laser_watchdog_late]
    assert len(late) == 1 and late[0].message.endswith("It was disarmed; arm it again.")
    decision = engine.fire_laser(source="test")
    assert not decision.accepted and aimed.laser.fired_at_s == []


def test_a_watchdog_that_cut_a_pulse_short_faults_the_engine(aimed: FakeRig) -> None:
    engine = aimed.engine
    aimed.require(engine.arm_laser(source="test"), "arm")
    aimed.require(engine.fire_laser(source="test"), "fire")
    assert engine.state.current is S.firing
    aimed.laser.watchdog_latch = WATCHDOG_LATE
    engine.advance(PERIOD_S)
    assert engine.state.current is S.fault
    assert _fault_cause(aimed) == f"laser: {WATCHDOG_LATE}"
    assert aimed.laser.shut_offs == [f"fault: {_fault_cause(aimed)}"]
    aimed.require(engine.reset(source="test"), "reset")
    assert aimed.laser.watchdog_latch is None


def test_a_pulse_the_enable_input_cut_short_is_reported_and_ends_firing(aimed: FakeRig) -> None:
    engine = aimed.engine
    aimed.require(engine.arm_laser(source="test"), "arm")
    aimed.require(engine.fire_laser(source="test"), "fire")
    t_fired_s = aimed.clock.now_s()
    engine.advance(5 * PERIOD_S)
    aimed.laser.pulses_cut_short = 1
    engine.advance(PERIOD_S)
    [event] = engine.events.events(codes=[EventCode.laser_pulse_cut_short])
    assert 5 * PERIOD_S - 1e-9 <= event.t_s - t_fired_s <= 6 * PERIOD_S + 1e-9  # at the next tick
    # Ready at once, not at the configured pulse's end (40 ms after firing).
    assert engine.state.current is S.ready
    engine.advance(0.1)
    assert len(engine.events.events(codes=[EventCode.laser_pulse_cut_short])) == 1


# ------------------------------------------------------------------------------------------------------ e-stop


def test_a_target_beyond_the_fibres_reach_is_refused_naming_the_workspace(ready: FakeRig) -> None:
    engine = ready.engine
    x_um, y_um = _tracking_target_under_the_fibre(ready)
    decision = engine.set_target(x_um + 2000.0, y_um, source="test")
    assert not decision.accepted
    assert "out of the laser's reach" in decision.reason and "|x| <= 1850 um" in decision.reason, decision.reason
    assert engine.set_target(x_um + 500.0, y_um, source="test").accepted


def test_an_aim_waits_for_a_frame_taken_at_rest_and_faults_if_none_comes(ready: FakeRig) -> None:
    engine = ready.engine
    x_um, y_um = _tracking_target_under_the_fibre(ready)
    ready.require(engine.set_target(x_um + 40.0, y_um, source="test"), "set target")
    ready.require(engine.move_to_target(source="test"), "move to target")
    ready.camera.paused = True  # the camera stalls: the newest estimate is of a frame taken before the move
    wait_s = engine.settings.camera_gone_fault_s  # as long as the camera may be late before it counts as gone
    ready.run_until(lambda: engine.state.current is not S.moving_to_target, wait_s + 3.0, "the aim to end")
    assert engine.state.current is S.fault
    cause = _fault_cause(ready)
    assert cause is not None and f"no camera frame registered on the tissue within {wait_s:g} s" in cause, cause
    assert not engine.events.events(codes=[EventCode.laser_aimed])


def test_an_aim_stalled_camera_that_resumes_in_time_is_aimed_on_its_frames(ready: FakeRig) -> None:
    engine = ready.engine
    x_um, y_um = _tracking_target_under_the_fibre(ready)
    ready.require(engine.set_target(x_um, y_um, source="test"), "set target")
    ready.require(engine.move_to_target(source="test"), "move to target")
    ready.camera.paused = True
    engine.run_until(lambda: False, 1.0, step_s=0.001)
    assert engine.state.current is S.moving_to_target  # settled long ago, but no frame at rest has come
    ready.camera.paused = False
    ready.run_until(lambda: engine.state.current is S.ready, 2.0, "aiming")
    aimed = engine.events.events(codes=[EventCode.laser_aimed])
    assert len(aimed) == 1


def test_estop_mid_move_holds_the_point_commanded_at_the_next_tick_with_the_motors_on(aimed: FakeRig) -> None:
    engine = aimed.engine
    x_um, y_um = _target_under_the_fibre(aimed)
    aimed.require(engine.set_target(x_um + 300.0, y_um, source="test"), "set target")
    start_um = engine.commanded_um
    t_start_s = aimed.clock.now_s()
    aimed.require(engine.move_to_target(source="test"), "move to target")
    # A 300 um minimum-jerk move at a mean of at most 1000 um/s takes 0.5625 s; half-way in time is half-way there.
    duration_s = 1.875 * 300.0 / engine.settings.approach_speed_um_s
    engine.advance_to(t_start_s + duration_s / 2.0)
    assert engine.state.current is S.moving_to_target
    calls_before = list(aimed.motors.calls)
    aimed.require(engine.estop(source="test"), "estop")
    t_estop_s = aimed.clock.now_s()
    commanded_at_estop_um = engine.commanded_um
    assert commanded_at_estop_um - start_um == pytest.approx([150.0, 0.0], abs=2.0)  # 1.9 um a tick at peak speed
    engine.advance(0.5)
    assert np.array_equal(engine.commanded_um, commanded_at_estop_um)
    after = aimed.analog_out.writes_after(t_estop_s)
    assert len(after) == 500 and np.all(after[:, 1:] == after[0, 1:])
    assert engine.state.current is S.estop and engine.interlock.latched_by == "estop"
    # The preloaded tube would spring back unpowered: the drives stay on.
    assert aimed.motors.calls == calls_before and aimed.motors.powered


@pytest.mark.parametrize(
    ("fps", "cause"),
    [
        # A camera short of its rate (a busy computer) is named as the cause, not the specimen.
        (20.0, "the camera delivered only 20 of its 120 frames per second: the computer may be too busy"),
        # At its rate, the still image never moves as the commands say: the mosaic stood still, and that is said
        # (this used to raise out of the control tick).
        (None, "the mosaic did not follow the scan; does the tissue have texture the camera can follow?"),
    ],
)
def test_a_phi_calibration_that_fails_names_late_or_rejected_frames_as_the_cause(fps: float | None, cause: str) -> None:
    rig = fake_engine(fps=fps)
    rig.bring_to_ready()
    rig.calibrate()
    engine = rig.engine
    assert engine.config.active_probe.fps == 120.0
    seq = engine.events.last_seq
    rig.require(engine.calibrate_phi(source="test"), "phi calibration")
    rig.run_until(lambda: engine.state.current is S.ready, 120.0, "the phi calibration's end")
    ended = [
        event
        for event in engine.events.events()
        if event.seq > seq and event.code in (EventCode.phi_failed, EventCode.phi_rejected, EventCode.phi_calibrated)
    ]
    assert len(ended) == 1 and ended[0].code is not EventCode.phi_calibrated, ended
    assert cause in ended[0].message, ended[0].message
    assert "is the specimen moving?" not in ended[0].message
    assert ended[0].details["frames"] > 0


def test_only_the_newest_scans_stay_in_memory(ready: FakeRig) -> None:
    """A session scanning for hours must not keep every mosaic: the newest scans_in_memory stay, older ones live in
    the archive (server.results writes each scan's files before it can be dropped)."""
    engine = ready.engine
    ready.calibrate()
    kept = engine.settings.scans_in_memory
    assert kept == 4
    plan = parse_plan({"pattern": "spiral", "diameter_um": 300.0, "speed_um_s": 1000.0})
    ids = []
    for _ in range(kept + 2):
        decision, record = engine.start_scan(plan, source="test")
        assert decision.accepted and record is not None, decision.reason
        ids.append(record.scan_id)
        ready.run_until(lambda: engine.state.current is S.ready, 30.0, "the scan's end")
    assert [record.scan_id for record in engine.scans] == ids[-kept:]
    assert engine.current_scan is not None and engine.current_scan.scan_id == ids[-1]
