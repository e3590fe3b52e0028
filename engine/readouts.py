"""The engine's read-outs built from its parts: telemetry per published tick, the status on demand, and a state
update per event, as the typed records of engine.telemetry. One module, so the parts each record is read from are
named in one place and the engine facade only asks for the record."""

from __future__ import annotations

import numpy as np

from engine.acquisition import Acquisition
from engine.control_timing import LoopTimingStats
from engine.events import Event
from engine.instrument_state import InstrumentStateMachine
from engine.laser_interlock import LaserInterlock
from engine.probe_calibration import ProbeCalibration
from engine.scan_record import ScanRecord
from engine.servo import VisualServo
from engine.telemetry import (
    CalibrationStatus,
    EngineStatus,
    LaserTargetStatus,
    LoopCounters,
    StateUpdate,
    Telemetry,
)
from engine.vectors import pair


def telemetry_sample(
    t_s: float,
    state: InstrumentStateMachine,
    planned: np.ndarray,
    commanded: np.ndarray,
    measured: np.ndarray,
    acquisition: Acquisition,
    servo: VisualServo,
    loop_stats: LoopTimingStats,
    scan: ScanRecord | None,
    interlock: LaserInterlock,
) -> Telemetry:
    """One tick's telemetry (built in the control loop: counters only, nothing that sorts or scans a window)."""
    estimate = acquisition.last_estimate
    est_drive = acquisition.last_estimate_drive_um
    status = servo.status
    position = None if scan is None else scan.position
    return Telemetry(
        t_s=t_s,
        state=state.current.value,
        desired=state.desired.value,
        planned_um=pair(planned),
        commanded_um=pair(commanded),
        measured_um=pair(measured),
        estimated_um=None if est_drive is None else pair(est_drive),
        servo_error_um=status.error_um,
        servo_correction_um=status.correction_um,
        registration_quality=None if estimate is None else estimate.quality,
        registration_accepted=None if estimate is None else estimate.accepted,
        position_um=None if position is None else position.position_um,
        position_source=None if position is None else position.source.value,
        position_sigma_um=None if position is None else position.sigma_um,
        # Counters only: the percentiles (a sort over the stats window) are computed on the reader's thread by
        # engine_status(), never in the control loop.
        frame_rate_hz=acquisition.frame_rate_hz,
        loop=LoopCounters(ticks_run=loop_stats.ticks_run, ticks_missed=loop_stats.ticks_missed),
        scan_id=None if scan is None else scan.scan_id,
        laser=interlock.snapshot(t_s),
    )


def engine_status(
    state: InstrumentStateMachine,
    acquisition: Acquisition,
    calibration: ProbeCalibration | None,
    loop_stats: LoopTimingStats,
    interlock: LaserInterlock,
    now_s: float,
    scan: ScanRecord | None,
    target: LaserTargetStatus | None,
) -> EngineStatus:
    """The engine's status now, with the control loop's timing percentiles (on the reader's thread)."""
    return EngineStatus(
        state=state.state_snapshot(),
        calibrated=CalibrationStatus(
            background=acquisition.pipeline is not None,
            phi=acquisition.image_to_drive is not None,
            phi_deg=None if calibration is None else calibration.phi_deg,
        ),
        loop=loop_stats.snapshot(),
        laser=interlock.snapshot(now_s),
        scan=None if scan is None else scan.summary(),
        target=target,
    )


def state_update(event: Event, state: InstrumentStateMachine) -> StateUpdate:
    """What the state topic carries for each event: the event and the state right after it."""
    return StateUpdate(event=event, state=state.state_snapshot())
