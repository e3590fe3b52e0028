"""Calibration routines the operator runs at the start of a session, stepped by the engine.

The engine calls advance() from the control loop and on_frame() / on_estimate() from the acquisition; a routine
commands motion and reports its end only through the engine's public methods (move_by, tip_arrived, start_deadline,
end_deadline, finish_routine, install_pipeline, install_calibration), so it cannot bypass the state machine.
RoutineHost names exactly those: the routines depend on that protocol, not on the Engine class that steps them.

Each routine holds itself to deadlines (engine.deadlines) planned from what it waits for: the darkfield routine its
frames at the probe's frame rate, each phi leg its move (length over speed) and the settle, so a camera that stops
delivering or a motor that stalls ends the routine in a fault naming it. The bundle's fit on the darkfield is
computation, not a wait for a device, and has no deadline: on a busy machine it may take a second or more.
"""

from __future__ import annotations

import logging
import math
from datetime import UTC, datetime
from typing import Protocol

import numpy as np

from engine.bundle_calibration import BundleCalibration, calibrate_bundle
from engine.config import InstrumentConfig
from engine.darkfield_check import measure_darkfield
from engine.deadlines import DeadlineSlot
from engine.engine_settings import EngineSettings
from engine.events import EventCode
from engine.json_types import JsonValue
from engine.mosaicker import FrameEstimate
from engine.motion import MotionProgram
from engine.ports import Frame
from engine.probe_calibration import ProbeCalibration, ProbeCalibrationError, fit_image_to_drive

log = logging.getLogger(__name__)


class RoutineHost(Protocol):
    """What a calibration routine uses of the engine (engine.engine.Engine is the one implementation)."""

    @property
    def config(self) -> InstrumentConfig: ...

    @property
    def settings(self) -> EngineSettings: ...

    @property
    def commanded_um(self) -> np.ndarray:
        """Where the tip is commanded now (drive frame, um)."""
        ...

    @property
    def camera_frame_rate_hz(self) -> float:
        """Frames per second the camera delivers now (0 before two frames)."""
        ...

    @property
    def tip_arrived(self) -> bool:
        """The encoders' readback is where the tip is commanded."""
        ...

    @property
    def bundle_calibration(self) -> BundleCalibration | None: ...

    def move_by(self, offset_um: np.ndarray, speed_um_s: float) -> tuple[np.ndarray, float]:
        """Move the tip by offset_um from where it is commanded; returns the start and the move's duration (s)."""
        ...

    def start_deadline(self, slot: DeadlineSlot, what: str, planned_s: float, waits_for_camera: bool = False) -> None:
        """From now, `what` must end within the deadline of planned_s (engine.deadlines; longer by the camera's
        ladder when it waits for frames, engine.camera_watch), or the engine faults."""
        ...

    def end_deadline(self, slot: DeadlineSlot) -> None:
        """What the slot's deadline waited for has ended in time."""
        ...

    @property
    def background(self) -> np.ndarray | None:
        """The darkfield in use (captured or loaded with the probe's calibration), None before one."""
        ...

    def install_pipeline(self, background: np.ndarray, bundle: BundleCalibration | None = None) -> None:
        """Start tracking on a darkfield background and the bundle measured on it (calibrated here when None;
        ValueError if it cannot be)."""
        ...

    def install_calibration(self, calibration: ProbeCalibration) -> None: ...

    def finish_routine(self, ok: bool, code: EventCode, message: str, **details: JsonValue) -> None:
        """The routine's end, logged with code and details; the state leaves calibrating."""
        ...


class CalibrationRoutine:
    """Base: what the engine may call. wants_frames routes raw frames to on_frame instead of the mosaicker."""

    name = "routine"
    wants_frames = False

    def __init__(self, engine: RoutineHost) -> None:
        self.engine = engine

    @property
    def waits_for_frames(self) -> bool:
        """The routine is waiting for camera frames now (a camera that stops delivering then faults the engine)."""
        return False

    def begin(self, t_s: float) -> None:
        """Called once the state machine has accepted the routine."""

    def advance(self, t_s: float, motion: MotionProgram) -> None:
        """Called every control tick with the motion program in force."""

    def on_frame(self, frame: Frame) -> None:
        """Called with each raw frame while wants_frames is True."""

    def on_estimate(self, frame: Frame, estimate: FrameEstimate, commanded_um: np.ndarray | None) -> None:
        """Called with each frame's position estimate."""


class BackgroundRoutine(CalibrationRoutine):
    """Averages frames (the operator holds the probe off the tissue) into the darkfield background, then has the
    engine calibrate the bundle on it and install the imaging pipeline."""

    name = "background"
    wants_frames = True

    def __init__(self, engine: RoutineHost) -> None:
        super().__init__(engine)
        self._sum: np.ndarray | None = None
        self._count = 0

    @property
    def waits_for_frames(self) -> bool:
        return self.wants_frames

    def begin(self, t_s: float) -> None:
        frames = self.engine.settings.background_frames
        self.engine.start_deadline(
            DeadlineSlot.operation,
            f"darkfield background: its {frames} frames",
            frames / self.engine.config.active_probe.fps,
            waits_for_camera=True,
        )

    def on_frame(self, frame: Frame) -> None:
        pixels = frame.pixels
        self._sum = pixels.astype(np.float64) if self._sum is None else self._sum + pixels
        self._count += 1
        if self._count < self.engine.settings.background_frames:
            return
        self.wants_frames = False
        self.engine.end_deadline(DeadlineSlot.operation)
        background = np.round(self._sum / self._count).astype(pixels.dtype)
        try:
            bundle = calibrate_bundle(background)
        except ValueError as error:
            self.engine.finish_routine(False, EventCode.background_failed, f"background calibration failed: {error}")
            return
        # Checked before anything is installed: a refused capture leaves the darkfield in use as it was.
        figures = measure_darkfield(background, bundle, self.engine.background)
        refusal = figures.refusal(self.engine.settings.darkfield_limits)
        if refusal is not None:
            self.engine.finish_routine(
                False, EventCode.background_failed, f"darkfield refused: {refusal}", **figures.as_details()
            )
            return
        self.engine.install_pipeline(background, bundle)
        self.engine.finish_routine(
            True,
            EventCode.background_captured,
            "darkfield background captured",
            frames=self._count,
            bundle_center_px=list(bundle.center_px),
            bundle_radius_px=bundle.radius_px,
            **figures.as_details(),
        )


class PhiRoutine(CalibrationRoutine):
    """The paper's phi calibration, fitted rather than adjusted by hand: straight legs, each pairing the commanded
    drive displacement with the mosaic's measured one, and a least-squares rotation through all pairs is phi. A fit
    whose legs disagree (the specimen moved) is refused.

    The legs are spokes through one centre, out along +u, across to -u and back, for u along x and then y (and
    further directions if configured). Why not the paper's repeated x lines: the mechanism's repeatable error
    differs between a leg's two ends and tilts that leg by its perpendicular part over the leg's length, so repeats of
    one 800 um line keep the same tilt (about 1.5 deg at the 90th percentile of the simulated mechanisms: 26 um at the
    laser fibre's 1 mm offset). Legs twice as long, across two directions, average the tilt down to about 0.45 deg.
    The centre is where the tip is, moved in just enough for every spoke to stay inside the workspace.
    """

    name = "phi"

    def __init__(self, engine: RoutineHost) -> None:
        super().__init__(engine)
        self._waypoints: list[np.ndarray] = []
        self._start_cmd: np.ndarray | None = None
        self._start_est: np.ndarray | None = None
        self._latest_est: np.ndarray | None = None
        self._latest_est_t_s = -math.inf
        self._settle_until_s: float | None = None
        self._pairs_drive: list[np.ndarray] = []
        self._pairs_image: list[np.ndarray] = []
        self._frames = 0
        self._rejected = 0
        self._lowest_rate_hz = math.inf
        self._legs = 0
        self._leg_from_um: np.ndarray | None = None
        self._leg_reanchored = False
        self._legs_repeated = 0

    @property
    def waits_for_frames(self) -> bool:
        return True

    def begin(self, t_s: float) -> None:
        self._waypoints = phi_waypoints_um(
            self.engine.commanded_um,
            self.engine.settings.calibration_scan_um,
            self.engine.settings.calibration_directions,
            self.engine.config.workspace.half_width_x_um,
            self.engine.config.workspace.half_width_y_um,
        )
        self._legs = len(self._waypoints)
        self._leg()

    def _leg(self) -> None:
        rate_hz = self.engine.camera_frame_rate_hz
        if rate_hz > 0:
            self._lowest_rate_hz = min(self._lowest_rate_hz, rate_hz)
        waypoint = self._waypoints.pop(0)
        self._leg_from_um = self.engine.commanded_um.copy()
        self._leg_reanchored = False
        offset = waypoint - self.engine.commanded_um
        self._start_cmd, duration_s = self.engine.move_by(offset, self._leg_speed_um_s())
        leg = self._legs - len(self._waypoints)
        self.engine.start_deadline(
            DeadlineSlot.step,
            f"phi calibration: leg {leg} of {self._legs} (the move, its settle and a frame at rest)",
            duration_s + self.engine.settings.settle_s,
            waits_for_camera=True,
        )
        self._start_est = self._latest_est
        self._settle_until_s = None

    def _leg_speed_um_s(self) -> float:
        """The configured leg speed, or slower when the camera delivers too few frames for the mosaic to follow it
        (a step of at most max_frame_step_fov of the field between frames; the move's peak is 1.875 x its mean)."""
        settings = self.engine.settings
        rate_hz = self.engine.camera_frame_rate_hz
        if rate_hz <= 0:
            return settings.calibration_scan_speed_um_s
        step_um = settings.max_frame_step_fov * self.engine.config.active_probe.fov_um
        return min(settings.calibration_scan_speed_um_s, max(rate_hz * step_um / 1.875, 20.0))

    def on_estimate(self, frame: Frame, estimate: FrameEstimate, commanded_um: np.ndarray | None) -> None:
        self._frames += 1
        if estimate.accepted:
            self._latest_est = np.asarray(estimate.position_um, dtype=float)
            self._latest_est_t_s = frame.t_acq_s
        else:
            self._rejected += 1
        if estimate.anchored:
            self._leg_reanchored = True

    def _frames_details(self) -> dict[str, JsonValue]:
        lowest = None if math.isinf(self._lowest_rate_hz) else round(self._lowest_rate_hz, 1)
        return {
            "frames": self._frames,
            "rejected_frames": self._rejected,
            "lowest_frame_rate_hz": lowest,
            "legs_repeated": self._legs_repeated,
        }

    def _why_not(self, specimen_cause: str) -> str:
        """The likeliest cause of a failed or refused fit, for the operator: frames that came too late or too few
        (a busy computer, a camera short of its rate) are named as such, not taken for a moving specimen."""
        shortfall = frames_shortfall(
            self._lowest_rate_hz, self.engine.config.active_probe.fps, self._frames, self._rejected
        )
        return shortfall or specimen_cause

    def advance(self, t_s: float, motion: MotionProgram) -> None:
        if not motion.done(t_s):
            return
        if self._settle_until_s is None:
            self._settle_until_s = t_s + self.engine.settings.settle_s
            return
        if t_s < self._settle_until_s or not self.engine.tip_arrived:
            return
        if self._latest_est_t_s < self._settle_until_s:
            # The leg's image displacement is read from a frame taken at rest: with frames late (a busy computer)
            # the newest estimate may be from while the tip still moved, and the legs would disagree.
            return
        if self._leg_reanchored and self._repeat_leg():
            return
        drive = self.engine.commanded_um - self._start_cmd
        if self._start_est is not None and self._latest_est is not None and float(np.hypot(*drive)) > 1.0:
            self._pairs_drive.append(drive)
            self._pairs_image.append(self._latest_est - self._start_est)
        if self._waypoints:
            self._leg()
            return
        self._finish()

    def _repeat_leg(self) -> bool:
        """A leg whose track restarted on the way (frames too late to register across: its end is where the
        prediction put it, not where the image says) is not measured; it is run again, back to its start and out,
        up to MAX_REPEATED_LEGS times in a calibration. Whether it is repeated."""
        if self._legs_repeated >= MAX_REPEATED_LEGS or self._leg_from_um is None:
            return False
        self._legs_repeated += 1
        log.info("phi calibration: leg repeated, its track restarted on the way (frames late)")
        self._waypoints[0:0] = [self._leg_from_um, self.engine.commanded_um.copy()]
        self._legs += 2
        self._leg()
        return True

    def _finish(self) -> None:
        engine = self.engine
        if len(self._pairs_drive) < 3:
            engine.finish_routine(
                False,
                EventCode.phi_failed,
                "phi calibration failed: the mosaic did not track the calibration scans; "
                + self._why_not("does the tissue have texture the camera can follow?"),
                **self._frames_details(),
            )
            return
        try:
            fit = fit_image_to_drive(np.array(self._pairs_drive), np.array(self._pairs_image))
        except ProbeCalibrationError as error:
            # The mosaic stood still while the tip moved (registration locked on the bundle, or no texture).
            engine.finish_routine(
                False,
                EventCode.phi_failed,
                f"phi calibration failed: {error}; "
                + self._why_not("does the tissue have texture the camera can follow?"),
                **self._frames_details(),
            )
            return
        limit_um = engine.settings.calibration_max_residual_um
        if fit.residual_um > limit_um:
            engine.finish_routine(
                False,
                EventCode.phi_rejected,
                f"phi calibration refused: the scans disagree by {fit.residual_um:.1f} um "
                f"(limit {limit_um:g} um); " + self._why_not("is the specimen moving?"),
                phi_deg=fit.phi_deg,
                residual_um=fit.residual_um,
                **self._frames_details(),
            )
            return
        # The mosaic is in um through the probe's known optics, so L stays 1: on tissue the fitted scale mixes the
        # optics with the drag of the tissue by the probe, which is exactly what the servo has to correct.
        engine.install_calibration(
            ProbeCalibration(
                probe=engine.config.probe, created_utc=datetime.now(UTC), phi_deg=fit.phi_deg, scale=1.0, fit=fit
            )
        )
        engine.finish_routine(
            True,
            EventCode.phi_calibrated,
            f"phi calibrated: {fit.phi_deg:.2f} deg",
            phi_deg=fit.phi_deg,
            fitted_scale=fit.scale,
            residual_um=fit.residual_um,
            legs=len(self._pairs_drive),
            **self._frames_details(),
        )


MAX_REPEATED_LEGS = 4
"""Phi legs run again at most this many times in one calibration (each one whose track restarted on the way)."""
SHORT_FRAME_RATE_FRACTION = 0.5
"""A camera delivering less than this fraction of the probe's frame rate is short of frames."""
MANY_REJECTED_FRACTION = 0.3
"""More than this fraction of a routine's frames rejected means the registration could not follow."""


def frames_shortfall(lowest_rate_hz: float, nominal_fps: float, frames: int, rejected: int) -> str | None:
    """Why the frames of a calibration could not carry it, in words an operator acts on, or None when they could.
    A camera short of its rate is named first: on a busy computer frames come late and few, and the scans then
    disagree as if the specimen had moved."""
    if math.isfinite(lowest_rate_hz) and lowest_rate_hz < SHORT_FRAME_RATE_FRACTION * nominal_fps:
        return (
            f"the camera delivered only {lowest_rate_hz:.0f} of its {nominal_fps:.0f} frames per second: the "
            "computer may be too busy to follow the calibration scans; close other programs or wait, then calibrate "
            "again"
        )
    if frames > 0 and rejected > MANY_REJECTED_FRACTION * frames:
        return (
            f"{100 * rejected / frames:.0f} % of the frames could not be registered: the tissue may lack texture "
            "the camera can follow, or it moved"
        )
    return None


def phi_waypoints_um(
    start_um: np.ndarray, leg_um: float, directions: int, half_width_x_um: float, half_width_y_um: float
) -> list[np.ndarray]:
    """The phi calibration's path (drive frame, um): for each of `directions` directions u spread over half a turn
    (x first, then y for two), the spoke ends centre + u leg/2 and centre - u leg/2, then the centre again. The centre
    is start_um moved in just enough for every spoke end to lie inside the workspace."""
    if directions < 1:
        raise ValueError(f"calibration_directions must be at least 1, got {directions}")
    half = leg_um / 2.0
    if half > min(half_width_x_um, half_width_y_um):
        raise ValueError(
            f"calibration_scan_um {leg_um:g} does not fit the workspace ({2 * half_width_x_um:g} x "
            f"{2 * half_width_y_um:g} um)"
        )
    centre = np.array(
        [
            float(np.clip(start_um[0], -half_width_x_um + half, half_width_x_um - half)),
            float(np.clip(start_um[1], -half_width_y_um + half, half_width_y_um - half)),
        ]
    )
    waypoints: list[np.ndarray] = []
    for k in range(directions):
        angle = np.pi * k / directions
        u = np.array([np.cos(angle), np.sin(angle)])
        waypoints += [centre + half * u, centre - half * u, centre.copy()]
    return waypoints
