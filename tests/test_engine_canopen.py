"""The engine on the simulated instrument's CANopen path: the real master and two simulated Faulhaber controllers on
a python-can virtual bus, stepped by the simulated world on a VirtualClock.

Detection times are instrument time and exact up to one status period, because the controllers and the master are
stepped at each status period of the world's time (drivers.sim.canopen.sim_bus):
  - an EMCY reaches the engine at its next readback: within readback_every_ticks control periods (5 ms);
  - a controller that falls silent faults the engine once its readback is stale: within can.stale_periods + 1 status
    periods (55 ms); node guarding then reports it lost once life_time_factor guard requests in a row went
    unanswered: 600 to 700 ms after the silence (guard time 100 ms x 6, plus up to one guard time).
The session tests share one calibrated session and run in file order; the silent controller cannot come back, so
that test comes last.
"""

from __future__ import annotations

import time
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.canopen.cia402 import DriveState
from drivers.canopen.faulhaber_protocol import FaulhaberCommand
from drivers.sim.instrument import SimInstrument, build_sim_instrument, start_sim_hardware
from endoscan.procedures import open_session
from endoscan.session import InstrumentSession
from engine.clock import RealClock, VirtualClock
from engine.engine import Engine
from engine.engine_devices import EngineDevices
from engine.events import EventKind
from engine.instrument_state import InstrumentState
from engine.process_setup import use_one_opencv_thread
from engine.scan_record import ScanStatus
from engine_sessions import RecordingAnalogOut, recover, run_until_running, spiral, with_fields
from sim_recordings import sim_config
from waiting import wait_until

S = InstrumentState
SMALL_SCAN_UM = 400.0
STATUS_PERIOD_S = 0.005
POS_QUERY = bytes([FaulhaberCommand.POS, 0, 0, 0, 0])


def drive_states(sim: SimInstrument) -> list[str]:
    return [state.drive_state for state in sim.motors.state()]


def fault_cause(engine: Engine) -> str:
    return engine.state.state_snapshot().fault_cause or ""


@pytest.fixture(scope="module")
def session() -> InstrumentSession:
    session = open_session(sim_config(phantom="cells", seed=5))
    session.engine.devices.analog_out = RecordingAnalogOut(session.engine.devices.analog_out)
    yield session
    session.close()


@pytest.fixture
def ready(session: InstrumentSession) -> InstrumentSession:
    recover(session)
    return session


def _run_until_fault(session: InstrumentSession, timeout_s: float) -> float:
    """Advance one control period at a time until the engine faults; the instrument time it did."""
    engine = session.engine
    assert engine.run_until(lambda: engine.state.current is S.fault, timeout_s, step_s=0.001), (
        f"no fault within {timeout_s} s (state {engine.state.current.value})"
    )
    return engine.clock.now_s()


# ------------------------------------------------------------------------------------------------ bring-up


def test_the_drives_stay_off_and_refuse_motion_until_the_engine_powers_them_on() -> None:
    config = sim_config(phantom="cells", seed=5)
    sim = build_sim_instrument(config, config.simulation, config.can)
    try:
        # Brought up: NMT operational, drives Switch On Disabled, position readback running.
        for state in sim.motors.state():
            assert (state.nmt_state, state.drive_state, state.faults) == ("OPERATIONAL", "SWITCH ON DISABLED", ())
            assert state.readback_count >= 1 and state.identity.device_name == "MCBL 3002 S CF"
        # A set-value on the analog inputs before Operation Enabled: the controllers see it but do not move.
        for k in range(1, 301):
            sim.analog_out.write_v(2.0, -1.0, k * 0.001)
        assert [controller.target_increments for controller in sim.motors.controllers] == [10_000, -5_000]
        assert list(sim.world.axes.angle_deg) == [0.0, 0.0]
        assert sim.motors.measured_deg() == (0.0, 0.0)
        assert sim.motors.master.command(0, FaulhaberCommand.POS) == 0

        use_one_opencv_thread()
        engine = Engine(
            config, EngineDevices(sim.analog_out, sim.camera, sim.motors, sim.laser), VirtualClock(sim.world.t_s)
        )
        assert engine.connect(source="test").accepted
        assert drive_states(sim) == ["SWITCH ON DISABLED"] * 2
        assert engine.power_on(source="test").accepted
        assert drive_states(sim) == ["OPERATION ENABLED"] * 2
        assert engine.run_until(lambda: engine.state.current is S.ready, 10.0)
        # Homed: the tip is at the centre, and the readback says so through CAN.
        assert np.allclose(sim.motors.measured_deg(), (0.0, 0.0), atol=0.01)
        assert engine.power_off(source="test").accepted
        assert engine.state.current is S.idle
        assert drive_states(sim) == ["SWITCH ON DISABLED"] * 2
        assert not sim.world.axes.enabled
    finally:
        sim.close()


def test_the_readback_is_the_encoder_at_each_status_period_of_instrument_time() -> None:
    """Stepped by the world, the readback is deterministic: each status period reads the encoders of that instant."""
    runs = []
    for _ in range(2):
        config = sim_config(phantom="cells", seed=5)
        sim = build_sim_instrument(config, config.simulation, config.can)
        try:
            sim.motors.power_on()
            readings = []
            for k in range(1, 1001):
                t_s = k * 0.001
                sim.analog_out.write_v(1.5 * np.sin(2 * np.pi * t_s), 1.0 * np.cos(2 * np.pi * t_s), t_s)
                if k % 5 == 0:
                    readings.append(sim.motors.measured_deg())
                    assert readings[-1] == pytest.approx(sim.world.axes.measured_deg(), abs=1e-12)
                    assert all(state.readback_age_s == 0.0 for state in sim.motors.state())
            runs.append(readings)
        finally:
            sim.close()
    assert runs[0] == runs[1]
    assert np.ptp(np.array(runs[0]), axis=0).min() > 1.0  # the axes really moved


def test_the_traffic_of_one_instrument_second_is_logged_and_read_back(tmp_path: Path) -> None:
    log_path = tmp_path / "traffic.blf"
    config = with_fields(sim_config(phantom="cells", seed=5), "can", log_file=str(log_path))
    sim = build_sim_instrument(config, config.simulation, config.can)
    try:
        sim.motors.power_on()
        for k in range(1, 1001):
            sim.analog_out.write_v(0.5, 0.5, k * 0.001)
    finally:
        sim.close()
    frames = list(can.LogReader(log_path))
    for node_id in (1, 2):
        queries = [f for f in frames if f.arbitration_id == 0x300 + node_id and bytes(f.data) == POS_QUERY]
        answers = [f for f in frames if f.arbitration_id == 0x280 + node_id and f.data[0] == FaulhaberCommand.POS]
        guards = [f for f in frames if f.arbitration_id == 0x700 + node_id and f.is_remote_frame]
        # One query at bring-up, then one per status period (200 Hz) and one guard request per guard time (100 ms)
        # of instrument time, however long the second took in wall time.
        assert len(queries) == 1 + 200 and len(answers) == len(queries)
        assert len(guards) == 1 + 10
        assert all(f.is_rx for f in answers) and not any(f.is_rx for f in queries)


def test_live_the_controllers_gate_the_simulated_hardware_process_through_its_shared_memory() -> None:
    """Live, the CAN pair stays in this process and drives the child's axes: still only in Operation Enabled."""
    config = sim_config(phantom="cells", seed=5)
    clock = RealClock()
    sim = start_sim_hardware(config, config.simulation, config.can, clock, seed=5)
    try:
        deg_per_v = config.actuator.deg_per_v
        sim.analog_out.write_v(1.0, -0.5, clock.now_s())
        time.sleep(0.3)  # time for unpowered axes to move, had they been driven: they must not
        assert sim.motors.measured_deg() == (0.0, 0.0)
        assert [controller.target_increments for controller in sim.motors.controllers] == [5_000, -2_500]
        sim.motors.power_on()
        wait_until(
            lambda: sim.motors.measured_deg() == pytest.approx((deg_per_v, -0.5 * deg_per_v), abs=0.01),
            1.0,
            "the powered axes reaching their set-values",
        )
        sim.motors.power_off()
        time.sleep(0.1)  # the child applies the power-off at its next loop; the readback follows a period later
        held = sim.motors.measured_deg()
        sim.analog_out.write_v(0.0, 0.0, clock.now_s())
        time.sleep(0.3)  # time for the axes to move to 0 V, had they still been driven: they must not
        assert sim.motors.measured_deg() == held
        assert all(state.faults == () and state.readback_count > 20 for state in sim.motors.state())
    finally:
        sim.close()


# ----------------------------------------------------------------------------------------- faults and reset


def test_an_emcy_mid_scan_faults_the_engine_holding_the_motors_and_reset_clears_it(ready: InstrumentSession) -> None:
    engine, sim = ready.engine, ready.sim
    record = run_until_running(ready, spiral(SMALL_SCAN_UM))
    engine.advance(0.5)
    t_emcy_s = engine.clock.now_s()
    sim.motors.controllers[1].inject_fault(0x8611)
    t_fault_s = _run_until_fault(ready, 0.1)
    assert t_fault_s - t_emcy_s <= engine.settings.readback_every_ticks * 0.001 + 1e-9
    assert "node 2 (y axis): EMCY 0x8611 following error" in fault_cause(engine)
    assert record.status is ScanStatus.faulted and len(record.estimates) > 30
    assert not engine.interlock.armed and engine.interlock.latched_by.startswith("fault")
    angles = sim.world.axes.angle_deg.copy()
    engine.advance(0.3)
    # Stopped: the drive in fault does not drive its motor (the simulated pair then holds both), and the engine
    # holds its output from the first tick after the fault.
    assert list(sim.world.axes.angle_deg) == list(angles)
    held = engine.devices.analog_out.writes_after(t_fault_s + 0.0015)
    assert len(held) >= 290 and np.all(np.diff(held[:, 1:], axis=0) == 0.0)
    # Fault policy: the drive that reported the error is off; the other holds, enabled, at the held set-value.
    assert drive_states(sim) == [DriveState.OPERATION_ENABLED.value, DriveState.FAULT.value]

    assert engine.reset(source="test").accepted
    assert engine.state.current is S.idle
    assert drive_states(sim) == ["SWITCH ON DISABLED"] * 2
    assert all(state.faults == () for state in sim.motors.state())
    assert engine.power_on(source="test").accepted
    ready.wait(ready.ready, 10.0, "homing after the fault reset")
    assert drive_states(sim) == ["OPERATION ENABLED"] * 2


def test_a_controller_fault_disarms_the_armed_laser(ready: InstrumentSession) -> None:
    engine, sim = ready.engine, ready.sim
    x0, y0, x1, y1 = engine.scans[-1].mosaic.bounds_um()
    ready.require(engine.set_target((x0 + x1) / 2.0, (y0 + y1) / 2.0, source="test"), "set target")
    ready.require(engine.move_to_target(source="test"), "move to target")
    ready.wait(ready.ready, 20.0, "move to target")
    ready.wait(lambda: engine.interlock.arm_refusal() is None, 2.0, "settling at the aim point")
    ready.require(engine.arm_laser(source="test"), "arm")
    assert engine.interlock.armed
    sim.motors.controllers[0].inject_fault(0x2310)
    _run_until_fault(ready, 0.1)
    assert "node 1 (x axis): EMCY 0x2310 over-current" in fault_cause(engine)
    assert not engine.interlock.armed and engine.interlock.latched_by.startswith("fault")
    assert sim.laser.pulses_delivered == 0
    assert not engine.fire_laser(source="test").accepted


def test_power_on_is_refused_naming_the_controller_that_cannot_enable(ready: InstrumentSession) -> None:
    engine, sim = ready.engine, ready.sim
    ready.require(engine.power_off(source="test"), "power off")
    # A drive faults while the engine is idle and has not read the readback since.
    sim.motors.controllers[0].inject_fault(0x4310)
    # In wall time, the instrument's time standing still: the statusword crossing the virtual bus.
    wait_until(lambda: drive_states(sim)[0] == DriveState.FAULT.value, 1.0, "the x controller reporting its fault")
    decision = engine.power_on(source="test")
    assert not decision.accepted
    assert "power_on refused in idle: motors: power on failed: node 1 (x axis): drive is in FAULT" in decision.reason
    assert engine.state.current is S.idle and drive_states(sim) == ["FAULT", "SWITCH ON DISABLED"]
    # The next readback brings the EMCY to the engine, idle or not.
    _run_until_fault(ready, 0.1)
    assert "node 1 (x axis): EMCY 0x4310 over-temperature" in fault_cause(engine)


def test_a_bus_off_mid_scan_faults_the_engine_naming_the_can_bus_with_the_laser_latched_off(
    ready: InstrumentSession, monkeypatch: pytest.MonkeyPatch
) -> None:
    engine, sim = ready.engine, ready.sim
    record = run_until_running(ready, spiral(SMALL_SCAN_UM))
    engine.advance(0.3)
    bus = sim.motors.master.bus
    assert bus is not None

    def bus_off(msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("bus off")

    monkeypatch.setattr(bus, "send", bus_off)  # what python-can raises once the interface is bus-off
    t_off_s = engine.clock.now_s()
    t_fault_s = _run_until_fault(ready, 0.1)
    # The next status period's query fails to send; the engine reads the cause at its next readback.
    assert t_fault_s - t_off_s <= STATUS_PERIOD_S + engine.settings.readback_every_ticks * 0.001 + 1e-9
    assert fault_cause(engine) == "motion drivers: CAN bus: send failed (bus off)"
    assert record.status is ScanStatus.faulted
    assert not engine.interlock.armed and engine.interlock.latched_by.startswith("fault")
    assert not engine.fire_laser(source="test").accepted and sim.laser.pulses_delivered == 0
    can_config = engine.config.can
    life_time_s = can_config.guard_time_ms * can_config.life_time_factor / 1000.0
    engine.advance(life_time_s + 0.1)
    held = engine.devices.analog_out.writes_after(t_fault_s + 0.0015)
    assert len(held) >= 490 and np.all(np.diff(held[:, 1:], axis=0) == 0.0)  # the engine holds its output
    # Unguarded for their life time, the controllers switched themselves off (the fault switches set at bring-up)
    # and said so by EMCY, which still arrives. The silence is not blamed on a node: the bus is the cause.
    assert drive_states(sim) == ["FAULT"] * 2 and not sim.world.axes.enabled
    for state in sim.motors.state():
        assert state.faults[0] == "CAN bus: send failed (bus off)"
        assert not any("readback" in fault or "node-guarding" in fault for fault in state.faults)
    decision = engine.reset(source="test")
    assert not decision.accepted and "CAN bus: send failed (bus off)" in decision.reason

    monkeypatch.undo()  # the interface recovers from bus-off
    assert engine.reset(source="test").accepted
    assert drive_states(sim) == ["SWITCH ON DISABLED"] * 2
    assert engine.power_on(source="test").accepted
    ready.wait(ready.ready, 10.0, "homing after the bus recovered")


def test_a_silent_controller_faults_the_engine_and_is_reported_lost_by_node_guarding(ready: InstrumentSession) -> None:
    engine, sim = ready.engine, ready.sim
    can_config = engine.config.can
    life_time_s = can_config.guard_time_ms * can_config.life_time_factor / 1000.0
    stale_s = can_config.stale_periods * STATUS_PERIOD_S
    record = run_until_running(ready, spiral(SMALL_SCAN_UM))
    engine.advance(0.3)
    t_silent_s = engine.clock.now_s()
    sim.motors.controllers[1].go_silent()
    angles = sim.world.axes.angle_deg.copy()
    t_fault_s = _run_until_fault(ready, 0.5)
    assert stale_s < t_fault_s - t_silent_s <= stale_s + STATUS_PERIOD_S + 1e-9
    assert "node 2 (y axis): no position readback" in fault_cause(engine)
    engine.advance(life_time_s + 0.2)
    lost = [
        event
        for event in engine.events.events(kinds=[EventKind.fault], t_from_s=t_silent_s)
        if "node-guarding requests in a row" in event.details["cause"]
    ]
    assert lost and "node 2 (y axis)" in lost[0].details["cause"] and "controller lost" in lost[0].details["cause"]
    # life_time_factor requests in a row unanswered, each judged when the next is sent: the first request after the
    # silence comes within a guard time of it, the judgement of the last a guard time after that request.
    guard_s = can_config.guard_time_ms / 1000.0
    assert life_time_s - 1e-9 <= lost[0].t_s - t_silent_s <= life_time_s + guard_s + 1e-9
    assert record.status is ScanStatus.faulted
    assert list(sim.world.axes.angle_deg) == list(angles)
    held = engine.devices.analog_out.writes_after(t_fault_s + 0.0015)
    assert len(held) >= 290 and np.all(np.diff(held[:, 1:], axis=0) == 0.0)
    assert not engine.interlock.armed and engine.interlock.latched_by.startswith("fault")
    # The lost controller cannot confirm that its power stage is off: the fault cannot be reset.
    decision = engine.reset(source="test")
    assert not decision.accepted and "node 2 (y axis)" in decision.reason
    assert engine.state.current is S.fault
