"""A scan slowed to the frames the camera delivers: the scan clock, the pacer, and the engine doing both.

The registration needs consecutive frames to overlap; at the planned speed a camera delivering an eighth of its
frames leaves steps of a sixth of the field between them and a mosaic of islands. The engine plays the plan slower
instead, keeping the step within max_frame_step_fov of the field, and says so.
"""

from __future__ import annotations

import numpy as np
import pytest

from endoscan.configuration import load_config
from engine.events import EventCode
from engine.instrument_state import InstrumentState
from engine.motion import ScanMotion
from engine.scan_pacing import ScanPacer, peak_speed_um_s
from engine.trajectory import Trajectory, build_trajectory, parse_plan
from fake_devices import FakeRig, fake_engine

S = InstrumentState
PLAN = {"pattern": "spiral", "diameter_um": 400.0, "speed_um_s": 1000.0}


def _trajectory() -> Trajectory:
    return build_trajectory(parse_plan(PLAN), load_config())


def test_the_scan_clock_runs_at_the_speed_factor_and_keeps_its_past() -> None:
    motion = ScanMotion(_trajectory(), t_start_s=10.0)
    motion.set_speed_factor(11.0, 0.5)
    assert motion.scan_time_s(13.0) == pytest.approx(2.0)
    assert motion.scan_time_s(10.5) == pytest.approx(0.5)  # a frame exposed before the change keeps its scan time
    motion.pause(13.0)
    assert motion.scan_time_s(20.0) == pytest.approx(2.0)
    motion.set_speed_factor(20.0, 0.25)  # while paused: kept for the resume
    assert motion.scan_time_s(21.0) == pytest.approx(2.0)
    motion.resume(21.0)
    assert motion.speed_factor == 0.25 and not motion.paused
    assert motion.scan_time_s(25.0) == pytest.approx(3.0)
    with pytest.raises(ValueError, match="speed factor must be in"):
        motion.set_speed_factor(25.0, 0.0)


def test_the_pacer_keeps_the_step_between_frames_within_the_limit() -> None:
    pacer = ScanPacer(max_step_um=24.0, planned_speed_um_s=1000.0)
    assert pacer.factor(0.0) == 1.0  # nothing known yet
    for k in range(10):
        pacer.on_frame(k / 120.0, k / 120.0 + 0.02)
    assert pacer.factor(9 / 120.0 + 0.021) == 1.0  # 8.3 um a frame at 120 frames/s
    for k in range(10):
        pacer.on_frame(1.0 + k / 20.0, 1.0 + k / 20.0 + 0.03)
    assert pacer.factor(1.45 + 0.031) == pytest.approx(24.0 / (1000.0 / 20.0))  # 20 frames/s: 0.48
    assert pacer.factor(1.45 + 0.03 + 2.0) == 0.05  # a camera that stopped: the floor
    pacer.resume(10.0)  # after a pause: the frames not taken while paused are not missing
    assert pacer.factor(10.01) == pytest.approx(0.48)


def test_the_plans_peak_speed_is_its_planned_speed() -> None:
    assert peak_speed_um_s(_trajectory()) == pytest.approx(1000.0, rel=0.02)


def _scan(rig: FakeRig) -> tuple[float, list]:
    engine = rig.engine
    rig.calibrate()
    decision, record = engine.start_scan(parse_plan(PLAN), source="test")
    assert decision.accepted and record is not None
    rig.run_until(lambda: engine.state.current is S.ready, 60.0, "the scan")
    return record, engine.events.events(codes=[EventCode.scan_slowed, EventCode.scan_speed_restored])


def _commanded_steps_um(record) -> np.ndarray:
    """The commanded tip's displacement between consecutive frames of the scan (drive frame, um)."""
    samples = record.sample_array()
    times = np.array([estimate.t_s for estimate in record.estimates])
    x = np.interp(times, samples[:, 0], samples[:, 3])
    y = np.interp(times, samples[:, 0], samples[:, 4])
    return np.hypot(np.diff(x), np.diff(y))


def test_a_camera_at_15_frames_a_second_slows_the_scan_to_keep_the_step_and_says_so() -> None:
    rig = fake_engine(fps=15.0)
    rig.bring_to_ready()
    record, events = _scan(rig)
    assert record.status.value == "completed"
    summary = record.summary()
    expected = 0.1 * rig.engine.config.active_probe.fov_um * 15.0 / 1000.0  # 0.36
    assert summary.slowest_speed_factor == pytest.approx(expected, rel=0.1)
    assert summary.frame_rate_hz == pytest.approx(15.0, rel=0.05)
    planned_s = _trajectory().duration_s
    assert summary.duration_s is not None and summary.duration_s > 0.9 * planned_s / expected
    steps = _commanded_steps_um(record)
    settled = steps[5:]  # the pacer needs a few frames to measure the rate
    assert np.percentile(settled, 95) <= 0.1 * 240.0 * 1.12, np.percentile(settled, 95)
    assert [event.code for event in events] == [EventCode.scan_slowed]
    assert "15 frames a second" in events[0].message and "36 %" in events[0].message


def test_a_camera_at_its_planned_rate_leaves_the_scan_at_its_planned_speed() -> None:
    rig = fake_engine()
    rig.bring_to_ready()
    record, events = _scan(rig)
    summary = record.summary()
    assert summary.slowest_speed_factor == 1.0 and events == []
    assert summary.duration_s == pytest.approx(_trajectory().duration_s, abs=0.05)
