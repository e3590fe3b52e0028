"""The engine's operational choices: how fast it approaches, how long it settles, how it runs its loops."""

from __future__ import annotations

from dataclasses import dataclass

from engine.darkfield_check import DarkfieldLimits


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
    """... plus this, or it is late (deadline.late, a warning; engine.deadlines); the camera's next frame in
    calibrating and scanning is held to the same rule (planned: one frame period) with a ladder of its own."""
    deadline_grace_s: float = 4.0
    """A late motion or routine that has not ended this much after its deadline is a fault, naming what did not end.
    On a busy 2-core machine (load average 12) a homing planned at 0.7 s passed its 2.4 s deadline and would have
    completed: the devices' readings, and the simulated devices themselves, run late on a busy computer."""
    camera_gone_fault_s: float = 5.0
    """No camera frame for this long in a state that works on frames: the camera is gone, and the engine faults.
    Between the frames' deadline (the rule above, about 1 s at 120 fps) and this the engine warns (camera.late) and
    waits: on a busy 2-core machine the simulated camera's frames stopped for over a second during phi calibrations
    that then completed, and a scan meanwhile goes on, positioned by the kinematics."""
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
    """No tick record from the control process for this long: it is late (a busy computer), a warning."""
    control_stall_fault_s: float = 0.5
    """No tick record for this long: the loop has stopped, and the engine faults. The drives hold the last
    set-point and the laser's hardware watchdog (100 ms) holds it off long before, so a late loop costs accuracy, not
    safety; a loop 51 ms late faulted live scans on a loaded machine when this was the warning's limit."""
    samples_history: int = 400
    calibration_scan_um: float = 1800.0
    """Length of each phi calibration leg (a spoke through the calibration's centre)."""
    calibration_max_residual_um: float = 30.0
    """RMS disagreement of the phi legs above which the fit is refused: the mechanism's own repeatable error (up
    to some 20 um RMS over 1.8 mm legs) passes, a specimen that moved during the scans (100s of um) does not."""
    calibration_scan_speed_um_s: float = 1000.0
    calibration_directions: int = 2
    darkfield_max_structure: float = 0.05
    """Relative structure a darkfield capture may show between 1.5 and 10 core spacings (engine.darkfield_check:
    0.014-0.035 measured on darkfields, 0.063-0.36 on tissue)."""
    darkfield_max_brightening: float = 1.5
    """A capture this many times as bright as the probe's previous darkfield is taken for tissue or light."""
    darkfield_max_fill_fraction: float = 0.5
    """A capture whose mean inside the bundle exceeds this fraction of the camera's full scale is not a darkfield."""
    scans_in_memory: int = 4
    """The session's newest scans kept whole in memory (their mosaics); older ones live in the archive."""
    max_frame_step_fov: float = 0.1
    """The largest step between two camera frames, as a fraction of the field of view, that scans and calibration
    legs are slowed to keep when the camera delivers fewer frames than planned (engine.scan_pacing)."""

    @property
    def darkfield_limits(self) -> DarkfieldLimits:
        return DarkfieldLimits(
            self.darkfield_max_structure, self.darkfield_max_brightening, self.darkfield_max_fill_fraction
        )
