"""The 1 kHz loop in a process of its own, live on the simulated instrument's hardware process."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.sim.instrument import start_sim_hardware
from endoscan.configuration import load_config
from endoscan.session import InstrumentSession, build_session
from engine.clock import RealClock
from engine.control_process import ControlProcess, commanded_of, planned_of
from engine.instrument_state import InstrumentState
from engine.kinematics_tables import kinematics_tables
from engine.motion import Hold, MoveTo
from engine.servo import CorrectionRamp
from engine.setpoint import SetpointKernel
from waiting import wait_until

ZERO_RAMP = CorrectionRamp(0.0, (0.0, 0.0), 0.0, (0.0, 0.0))


@pytest.fixture(scope="module")
def hardware():
    config = load_config()
    clock = RealClock()
    sim = start_sim_hardware(config, config.simulation, config.can, clock, seed=3)
    sim.motors.power_on()
    yield sim, clock, config
    sim.close()


@pytest.fixture()
def loop(hardware) -> Iterator[ControlProcess]:
    sim, clock, config = hardware
    process = ControlProcess(config, sim.analog_out.hand_over(), clock, Hold(np.zeros(2)), ZERO_RAMP, spin_s=0.0002)
    yield process
    process.close()


def _collect(process: ControlProcess, duration_s: float) -> np.ndarray:
    rows = []
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        rows.append(process.drain())
        time.sleep(0.002)  # drained every 2 ms, as the engine's supervisor drains it, for the whole duration
    rows.append(process.drain())
    return np.concatenate(rows)


def test_each_tick_sends_the_programs_setpoint_at_its_own_deadline_and_the_tip_gets_there(hardware, loop) -> None:
    sim, clock, config = hardware
    move = MoveTo(np.zeros(2), np.array([300.0, -150.0]), clock.now_s(), 1000.0)
    loop.send_program(move, servo_on=False)
    rows = _collect(loop, 0.8)
    assert "in its own process" in loop.scheduler
    with pytest.raises(RuntimeError, match="handed over"):  # one writer only: the loop's process
        sim.analog_out.write_v(0.0, 0.0, clock.now_s())
    # Deadlines on the one grid t0 + k * period: no drift, whatever each tick's lateness.
    ks, ts = rows[:, 0], rows[:, 1]
    assert np.all(np.diff(ks) >= 1)
    assert np.allclose(np.diff(ts), np.diff(ks) * loop.period_s, atol=1e-9)
    # Every tick index from the first on either ran or was counted missed (a late start skips the first few).
    ran = len(rows) + loop.stats.ticks_missed
    assert ran == pytest.approx(int(ks[-1]) + 1, abs=1)
    assert 700 <= ran <= 900
    # After the move message, every tick commands exactly what the program says for its deadline.
    followed = rows[ts > move.t_start_s + 0.005]
    expected = np.array([move.setpoint_um(t) for t in followed[:, 1]])
    assert np.allclose(np.array([commanded_of(r) for r in followed]), expected, atol=1e-9)
    assert np.allclose(np.array([planned_of(r) for r in followed]), expected, atol=1e-9)
    # The simulated hardware, a process of its own, moves the axes when it gets the cores: waited for.
    forward = kinematics_tables(config)[1]

    def tip_um() -> list[float]:
        return [float(v) for v in forward.tip_um(*sim.motors.measured_deg())]

    wait_until(lambda: np.hypot(*(np.array(tip_um()) - [300.0, -150.0])) < 5.0, 10.0, "the tip at the move's end")
    tip = np.array(tip_um())
    assert np.hypot(*(tip - [300.0, -150.0])) < 5.0, tip
    snapshot = loop.stats.snapshot()
    print(
        f"control process: lateness p50 {snapshot.lateness_p50_us:.0f} us, "
        f"p99 {snapshot.lateness_p99_us:.0f} us, max {snapshot.lateness_max_us:.0f} us; "
        f"missed {loop.stats.ticks_missed} of {ran}"
    )


def test_hold_here_stops_the_commanded_motion_within_one_tick(hardware, loop) -> None:
    _, clock, _ = hardware
    loop.send_program(MoveTo(np.zeros(2), np.array([-800.0, 600.0]), clock.now_s(), 400.0), servo_on=False)
    _collect(loop, 0.3)
    t_hold_s = clock.now_s()
    loop.hold_here()
    rows = _collect(loop, 0.2)
    after = rows[rows[:, 1] > t_hold_s + loop.period_s + 0.0005]
    before = rows[rows[:, 1] < t_hold_s]
    assert len(after) > 150
    commanded = np.array([commanded_of(r) for r in after])
    assert np.all(commanded == commanded[0]), "the tip must hold one point from the next tick on"
    moving = np.array([commanded_of(r) for r in before])
    if len(moving) >= 2:
        step_um = np.hypot(*(commanded[0] - moving[-1]))
        assert step_um < 400.0 * 2 * loop.period_s + 1e-6, step_um  # no further than the move goes in two ticks


def test_the_servo_ramp_is_applied_only_with_the_servo_on_and_the_workspace_cut_is_reported(hardware, loop) -> None:
    _, clock, config = hardware
    now_s = clock.now_s()
    loop.publish_ramp(CorrectionRamp(now_s, (0.0, 0.0), now_s + 0.05, (30.0, -20.0)))
    loop.send_program(Hold(np.zeros(2)), servo_on=False)
    rows = _collect(loop, 0.1)
    assert np.allclose([commanded_of(r) for r in rows], 0.0)
    loop.send_program(Hold(np.zeros(2)), servo_on=True)
    rows = _collect(loop, 0.2)
    # From the tick that took the program (when the message arrives depends on the machine's load) on, every tick
    # after the ramp's end commands the full correction.
    commanded = np.array([commanded_of(r) for r in rows])
    applied = np.flatnonzero(np.abs(commanded).max(axis=1) > 1e-9)
    assert applied.size, "the servo's correction was never applied"
    after = rows[applied[0] :]
    settled = after[after[:, 1] > now_s + 0.05]
    assert len(settled) > 50
    assert np.allclose([commanded_of(r) for r in settled], [30.0, -20.0])
    edge_x_um = config.workspace.half_width_x_um
    loop.send_program(Hold(np.array([edge_x_um - 10.0, 0.0])), servo_on=True)
    rows = _collect(loop, 0.1)
    last = rows[-1]
    assert np.allclose(commanded_of(last), [edge_x_um, -20.0])
    assert np.allclose(last[6:8], [20.0, 0.0]), "requested minus commanded on the clamped axis only"
    kernel = SetpointKernel(config)
    assert kernel.setpoint(np.array([edge_x_um - 10.0, 0.0]), np.array([30.0, -20.0])).clamped


def test_an_analog_output_that_fails_ends_the_loop_naming_the_cause() -> None:
    config = load_config()
    clock = RealClock()
    sim = start_sim_hardware(config, config.simulation, config.can, clock, seed=4)
    process = ControlProcess(config, sim.analog_out.hand_over(), clock, Hold(np.zeros(2)), ZERO_RAMP, spin_s=0.0002)
    try:
        _collect(process, 0.1)
        assert process.failure is None
        sim.close()

        def failure() -> str | None:
            process.drain()  # drained meanwhile, as the engine's supervisor does
            return process.failure

        assert "stopped responding" in wait_until(failure, 15.0, "the loop reporting the failed output")
        process.hold_here()  # to a loop that has ended: no exception, the failure stays the first cause
        process.send_program(Hold(np.zeros(2)), servo_on=False)
        assert "stopped responding" in process.failure
    finally:
        process.close()


@pytest.fixture()
def live_session() -> Iterator[InstrumentSession]:
    session = build_session(load_config(), realtime=True)
    yield session
    session.close()


def test_the_live_engine_runs_its_loop_in_that_process_and_faults_when_it_stops(
    live_session: InstrumentSession,
) -> None:
    engine = live_session.engine
    assert "in its own process" in engine.loop_scheduler
    assert engine.connect(source="test").accepted and engine.power_on(source="test").accepted
    live_session.wait(lambda: engine.state.current is InstrumentState.ready, 10.0, "homing")
    ticks_before = engine.loop_stats.ticks_run
    time.sleep(0.3)  # a window of wall time in which at least 200 of the 300 ticks must be handled
    assert engine.loop_stats.ticks_run - ticks_before >= 200, "the engine handles every tick the process records"
    assert engine.status().loop.lateness_p50_us is not None
    engine._runner.control_process._process.kill()  # the loop's process dies: the instrument must stop, with the cause
    live_session.wait(lambda: engine.state.current is InstrumentState.fault, 2.0, "the fault")
    cause = engine.state.state_snapshot().fault_cause
    assert cause.startswith("control loop:"), cause


def test_a_loop_that_is_late_is_a_warning_and_one_that_stops_is_a_fault(live_session: InstrumentSession) -> None:
    """A busy computer can hold the loop's process back for tens of ms (SIGSTOP stands in for the scheduler): a
    warning, and the instrument goes on; held past control_stall_fault_s it is a fault naming how long."""
    engine = live_session.engine
    assert engine.connect(source="test").accepted and engine.power_on(source="test").accepted
    live_session.wait(lambda: engine.state.current is InstrumentState.ready, 10.0, "homing")
    pid = engine._runner.control_process._process.pid
    seq = engine.events.last_seq

    def codes() -> list[str]:
        return [event.code.value for event in engine.events.events() if event.seq > seq]

    os.kill(pid, signal.SIGSTOP)
    time.sleep(0.2)
    os.kill(pid, signal.SIGCONT)
    wait_until(lambda: "control.on_time" in codes(), 5.0, "the loop keeping time again")
    assert engine.state.current is InstrumentState.ready
    late = next(event for event in engine.events.events() if event.seq > seq and event.code.value == "control.late")
    assert late.message.startswith("The control loop is late: no tick for ")
    assert late.message.endswith("the instrument stops if this lasts 0.5 s.")

    os.kill(pid, signal.SIGSTOP)
    try:
        live_session.wait(lambda: engine.state.current is InstrumentState.fault, 5.0, "the fault")
    finally:
        os.kill(pid, signal.SIGCONT)
    cause = engine.state.state_snapshot().fault_cause
    assert cause.startswith("control loop: no tick for ") and int(cause.split()[-2]) >= 500, cause
