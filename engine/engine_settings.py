"""The engine's operational choices: how fast it approaches, how long it settles, how it runs its loops."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EngineSettings:
    """Operational choices of the engine that are not properties of the instrument."""

    approach_speed_um_s: float = 1000.0
    settle_s: float = 0.25
    arrival_tolerance_um: float = 10.0
    """A move has arrived once its settle time has passed and the encoders' readback is within this of the goal: a
    motor that stalls never arrives, and its deadline ends the wait (engine.deadlines)."""
    deadline_planned_factor: float = 2.0
    """Every motion, settle, routine, aim and pulse must end within this many times its planned duration ..."""
    deadline_allowance_s: float = 1.0
    """... plus this, or the engine faults naming what did not end (engine.deadlines); the camera's next frame
    in calibrating, scanning and moving_to_target is held to the same rule (planned: one frame period)."""
    background_frames: int = 16
    target_tolerance_um: float = 3.0
    target_iterations: int = 6
    telemetry_hz: float = 60.0
    readback_every_ticks: int = 5
    switch_interval_s: float = 0.0001
    spin_s: float = 0.0
    control_process: bool = True
    """Live, run the 1 kHz loop in a process of its own (engine.control_process) when the analog outputs can be
    handed over; otherwise on a thread of the engine's process."""
    control_process_spin_s: float = 0.0002
    """The control process spins this long before each deadline (it has a core's scheduler to itself, not a lock)."""
    control_stall_s: float = 0.05
    """No tick record from the control process for this long: it has stopped, and the engine faults."""
    samples_history: int = 400
    calibration_scan_um: float = 1800.0
    """Length of each phi calibration leg (a spoke through the calibration's centre)."""
    calibration_max_residual_um: float = 30.0
    """RMS disagreement of the phi legs above which the fit is refused: the mechanism's own repeatable error (up
    to some 20 um RMS over 1.8 mm legs) passes, a specimen that moved during the scans (100s of um) does not."""
    calibration_scan_speed_um_s: float = 1000.0
    calibration_directions: int = 2
    max_frame_step_fov: float = 0.1
    """The largest step between two camera frames, as a fraction of the field of view, that scans and calibration
    legs are slowed to keep when the camera delivers fewer frames than planned (engine.scan_pacing)."""
