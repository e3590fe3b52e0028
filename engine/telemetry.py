"""The engine's read-outs as the messages its consumers receive: telemetry per published tick, the status on demand,
and a state update per event. One module, so that every field the console and the server read is named here."""

from __future__ import annotations

from typing import Any

import numpy as np

from engine.acquisition import Acquisition
from engine.control_timing import LoopTimingStats
from engine.events import Event
from engine.instrument_state import InstrumentStateMachine
from engine.laser_interlock import LaserInterlock
from engine.probe_calibration import ProbeCalibration
from engine.scan_record import ScanRecord
from engine.servo import VisualServo
from engine.vectors import pair


def telemetry_message(t_s: float, state: InstrumentStateMachine, planned: np.ndarray, commanded: np.ndarray,
                      measured: np.ndarray, acquisition: Acquisition, servo: VisualServo, loop_stats: LoopTimingStats,
                      scan: ScanRecord | None, interlock: LaserInterlock) -> dict[str, Any]:
    """One tick's telemetry (built in the control loop: counters only, nothing that sorts or scans a window)."""
    estimate = acquisition.last_estimate
    est_drive = acquisition.last_estimate_drive_um
    status = servo.status
    return {
        "t_s": t_s, "state": state.current.value, "desired": state.desired.value,
        "planned_um": pair(planned), "commanded_um": pair(commanded), "measured_um": pair(measured),
        "estimated_um": None if est_drive is None else pair(est_drive),
        "servo_error_um": status.error_um, "servo_correction_um": status.correction_um,
        "registration_quality": None if estimate is None else estimate.quality,
        "registration_accepted": None if estimate is None else estimate.accepted,
        # Counters only: the percentiles (a sort over the stats window) are computed on the reader's thread by
        # status(), never in the control loop.
        "frame_rate_hz": acquisition.frame_rate_hz,
        "loop": {"ticks_run": loop_stats.ticks_run, "ticks_missed": loop_stats.ticks_missed},
        "scan_id": None if scan is None else scan.scan_id,
        "laser": interlock.snapshot(t_s),
    }


def status_message(state: InstrumentStateMachine, acquisition: Acquisition, calibration: ProbeCalibration | None,
                   loop_stats: LoopTimingStats, interlock: LaserInterlock, now_s: float,
                   scan: ScanRecord | None) -> dict[str, Any]:
    """The engine's status now, with the control loop's timing percentiles (on the reader's thread)."""
    return {
        "state": state.state_snapshot(),
        "calibrated": {"background": acquisition.pipeline is not None, "phi": acquisition.image_to_drive is not None,
                       "phi_deg": None if calibration is None else calibration.phi_deg},
        "loop": loop_stats.snapshot(),
        "laser": interlock.snapshot(now_s),
        "scan": None if scan is None else scan.summary(),
    }


def state_update(event: Event, state: InstrumentStateMachine) -> dict[str, Any]:
    """What the state topic carries for each event: the event and the state right after it."""
    return {"event": event.as_dict(), "state": state.state_snapshot()}
