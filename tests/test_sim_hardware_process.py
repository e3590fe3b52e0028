"""The simulated instrument as separate hardware: its own process on the engine's clock, reached through proxies."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from drivers.laser.daq_trigger import LaserRefusedError
from drivers.sim import hardware_process
from drivers.sim.hardware_process import SimHardwareProcess
from drivers.sim.instrument import start_sim_hardware
from drivers.sim.laser_hardware import TIMEBASE_S, PulseEnd
from endoscan.configuration import load_config
from engine.clock import RealClock
from waiting import wait_until


@pytest.fixture(scope="module")
def hardware():
    config = load_config()
    clock = RealClock()
    sim = start_sim_hardware(config, config.simulation, config.can, clock, seed=7)
    sim.motors.power_on()  # the motor controllers come up with their power stages off
    yield sim, clock, config
    sim.close()


def _frames_for(sim, clock, duration_s: float) -> list:
    frames = []
    end = clock.now_s() + duration_s
    while clock.now_s() < end:
        frame = sim.camera.grab(clock.now_s())
        if frame is not None:
            frames.append(frame)
        time.sleep(0.001)  # a camera poll paced as the engine's acquisition loop paces it, for the whole duration
    return frames


def test_frames_arrive_at_the_probe_rate_on_the_engines_clock(hardware):
    sim, clock, config = hardware
    frames = _frames_for(sim, clock, 1.0)
    assert len(frames) > 10  # how many in a second of wall time is the machine's (bench_engine_realtime.py)
    seqs = [f.seq for f in frames]
    assert seqs == sorted(set(seqs))
    times = np.array([f.t_acq_s for f in frames])
    # On the hardware's own clock each frame is a whole number of probe periods after the previous one (a starved
    # machine drops frames, it does not shift them).
    periods = np.diff(times) * config.active_probe.fps
    np.testing.assert_allclose(periods, np.round(periods), atol=0.01)
    assert np.all(np.round(periods) >= 1)
    # Acquired in the last moments on the same clock: the child keeps the parent's time.
    assert 0.0 < clock.now_s() - times[-1] < 0.1
    assert frames[0].pixels.shape == (640, 640) and frames[0].pixels.dtype == np.uint8


def test_setpoints_move_the_axes_and_the_encoders_report_it(hardware):
    sim, clock, config = hardware
    deg_per_v = config.actuator.deg_per_v
    sim.analog_out.write_v(1.0, -0.5, clock.now_s())
    wait_until(
        lambda: sim.motors.measured_deg() == pytest.approx((1.0 * deg_per_v, -0.5 * deg_per_v), abs=0.01),
        2.0,
        "the encoders reporting the axes at 1 V and -0.5 V",
    )
    sim.analog_out.write_v(0.0, 0.0, clock.now_s())
    wait_until(
        lambda: np.allclose(sim.motors.measured_deg(), (0.0, 0.0), atol=0.01),
        2.0,
        "the encoders reporting the axes back at 0 V",
    )
    with pytest.raises(ValueError, match="non-finite"):
        sim.analog_out.write_v(float("nan"), 0.0, clock.now_s())


def test_lifting_the_probe_shows_the_darkfield_and_the_laser_marks_once_per_pulse(hardware):
    sim, clock, config = hardware
    on_tissue = np.mean([f.pixels.mean() for f in _frames_for(sim, clock, 0.1)])
    sim.operator.lift_probe()  # returns once the child has lifted it
    # A frame whose mid-exposure is a frame period after the lift was exposed with the probe lifted; the frames
    # before it are dropped.
    exposed_lifted_from_s = clock.now_s() + 1.0 / config.active_probe.fps

    def frame_exposed_lifted():
        frame = sim.camera.grab(clock.now_s())
        return frame is not None and frame.t_acq_s >= exposed_lifted_from_s

    wait_until(frame_exposed_lifted, 2.0, "a frame exposed with the probe lifted")
    lifted = np.mean([f.pixels.mean() for f in _frames_for(sim, clock, 0.1)])
    sim.operator.lower_probe()
    assert lifted < 0.8 * on_tissue
    sim.laser.fire(clock.now_s())
    wait_until(lambda: sim.laser.pulses_delivered >= 1, 2.0, "the pulse delivered by the child")
    assert sim.laser.pulses_delivered == 1
    shots = sim.truth.laser_shots
    assert len(shots) == 1
    # The fibre sits 1000 um to the +x side of the probe (config laser offset).
    assert shots[0].spot_drive_um[0] - 1000.0 == pytest.approx(0.0, abs=40.0)
    # The hardware timed the pulse: the configured 40 ms on its own time base.
    assert sim.laser.wait_pulse_end(10.0)
    [pulse] = sim.laser.pulse_records()
    assert pulse.ended_by is PulseEnd.counter
    assert pulse.length_s == pytest.approx(config.laser.pulse_ms / 1000.0, abs=TIMEBASE_S)


def test_the_operators_enable_key_gates_the_laser_in_the_hardware(hardware):
    sim, clock, _ = hardware
    sim.laser.set_enable(False)
    assert sim.laser.interlock_ok() is False
    with pytest.raises(LaserRefusedError, match="hardware enable is open"):
        sim.laser.fire(clock.now_s())
    sim.laser.set_enable(True)
    assert sim.laser.interlock_ok() is True
    assert sim.laser.pulses_delivered == 1


def test_the_ground_truth_follows_the_tip_over_the_dragged_tissue(hardware):
    sim, clock, config = hardware
    before_s = clock.now_s()
    start = sim.truth.probe_on_tissue_at(before_s)
    sim.analog_out.write_v(0.5, 0.0, before_s)
    # Two time constants of the tissue's drag (0.3 s): a relaxation, not an event to wait for; the tolerance below
    # allows for the rest of it.
    time.sleep(0.6)
    moved = sim.truth.probe_on_tissue_at(clock.now_s()) - start
    # 0.5 V is 332 um of tip motion; the tissue follows 14.5 % of it (drag), the mechanism errs by up to 30 um.
    expected_um = 0.5 * config.workspace.tip_um_per_v * (1.0 - config.simulation.tissue.drag_gain)
    assert moved[0] == pytest.approx(expected_um, abs=40.0)
    assert abs(moved[1]) < 40.0
    sim.analog_out.write_v(0.0, 0.0, clock.now_s())


def test_a_hardware_process_that_dies_while_starting_is_reported_at_once_with_its_exit_code(tmp_path):
    config = load_config()
    missing = tmp_path / "no_such_phantom.png"
    simulation = config.simulation.model_copy(
        update={"tissue": config.simulation.tissue.model_copy(update={"phantom": str(missing)})}
    )
    with pytest.raises(RuntimeError) as raised:
        SimHardwareProcess(config, simulation, RealClock(), seed=7)
    # Not after START_TIMEOUT_S: the wait ends when the child exits.
    assert str(raised.value) == "the simulated instrument's process did not start: it exited (code 1)"


def test_a_slow_start_says_so_while_it_waits_naming_the_limit(monkeypatch, caplog):
    """On a busy machine start-up takes many seconds: whoever waits sees it is starting, not hung. (The progress
    interval is shortened here so that an ordinary start of a second or two shows it.)"""
    monkeypatch.setattr(hardware_process, "_PROGRESS_EVERY_S", 0.05)
    config = load_config()
    caplog.set_level(logging.WARNING, logger=hardware_process.__name__)
    process = SimHardwareProcess(config, config.simulation, RealClock(), seed=7)
    try:
        lines = [record.getMessage() for record in caplog.records if "still starting" in record.getMessage()]
        assert lines, "no progress while the simulated instrument's process started"
        assert all(
            line.endswith(f"(waiting up to {hardware_process.START_TIMEOUT_S:.0f} s; the computer is busy)")
            for line in lines
        )
    finally:
        process.close()
