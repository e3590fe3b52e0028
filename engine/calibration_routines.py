"""Calibration routines the operator runs at the start of a session, stepped by the engine.

The engine calls advance() from the control loop and on_frame() / on_estimate() from the acquisition; a routine
commands motion and reports its end only through the engine's public methods (move_by, finish_routine,
install_pipeline, install_calibration), so it cannot bypass the state machine. RoutineHost names exactly those: the
routines depend on that protocol, not on the Engine class that steps them.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Protocol

import numpy as np

from engine.bundle_calibration import BundleCalibration
from engine.config import InstrumentConfig
from engine.engine_settings import EngineSettings
from engine.events import EventCode
from engine.json_types import JsonValue
from engine.mosaicker import FrameEstimate
from engine.motion import MotionProgram
from engine.ports import Frame
from engine.probe_calibration import ProbeCalibration, fit_image_to_drive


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
    def bundle_calibration(self) -> BundleCalibration | None: ...

    def move_by(self, offset_um: np.ndarray, speed_um_s: float) -> np.ndarray:
        """Move the tip by offset_um from where it is commanded; returns the start."""
        ...

    def install_pipeline(self, background: np.ndarray) -> None:
        """Calibrate the bundle on a darkfield background (ValueError if it cannot) and start tracking."""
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

    def on_frame(self, frame: Frame) -> None:
        pixels = frame.pixels
        self._sum = pixels.astype(np.float64) if self._sum is None else self._sum + pixels
        self._count += 1
        if self._count < self.engine.settings.background_frames:
            return
        self.wants_frames = False
        background = np.round(self._sum / self._count).astype(pixels.dtype)
        try:
            self.engine.install_pipeline(background)
        except ValueError as error:
            self.engine.finish_routine(False, EventCode.background_failed, f"background calibration failed: {error}")
            return
        bundle = self.engine.bundle_calibration
        self.engine.finish_routine(
            True,
            EventCode.background_captured,
            "darkfield background captured",
            frames=self._count,
            bundle_center_px=None if bundle is None else list(bundle.center_px),
            bundle_radius_px=None if bundle is None else bundle.radius_px,
        )


class PhiRoutine(CalibrationRoutine):
    """The paper's phi calibration, fitted rather than adjusted by hand: repeated linear x scans, each out and back;
    every leg pairs the commanded drive displacement with the mosaic's measured one, and a least-squares rotation
    through all pairs is phi. A fit whose legs disagree (the specimen moved) is refused."""

    name = "phi"

    def __init__(self, engine: RoutineHost) -> None:
        super().__init__(engine)
        self._legs_done = 0
        self._outward = True
        self._start_cmd: np.ndarray | None = None
        self._start_est: np.ndarray | None = None
        self._latest_est: np.ndarray | None = None
        self._settle_until_s: float | None = None
        self._pairs_drive: list[np.ndarray] = []
        self._pairs_image: list[np.ndarray] = []

    def begin(self, t_s: float) -> None:
        self._leg()

    def _leg(self) -> None:
        settings = self.engine.settings
        distance = settings.calibration_scan_um * (1.0 if self._outward else -1.0)
        self._start_cmd = self.engine.move_by(np.array([distance, 0.0]), settings.calibration_scan_speed_um_s)
        self._start_est = self._latest_est
        self._settle_until_s = None

    def on_estimate(self, frame: Frame, estimate: FrameEstimate, commanded_um: np.ndarray | None) -> None:
        if estimate.accepted:
            self._latest_est = np.asarray(estimate.position_um, dtype=float)

    def advance(self, t_s: float, motion: MotionProgram) -> None:
        if not motion.done(t_s):
            return
        if self._settle_until_s is None:
            self._settle_until_s = t_s + self.engine.settings.settle_s
            return
        if t_s < self._settle_until_s:
            return
        if self._start_est is not None and self._latest_est is not None:
            self._pairs_drive.append(self.engine.commanded_um - self._start_cmd)
            self._pairs_image.append(self._latest_est - self._start_est)
        self._legs_done += 1
        self._outward = not self._outward
        if self._legs_done < 2 * self.engine.settings.calibration_repeats:
            self._leg()
            return
        self._finish()

    def _finish(self) -> None:
        engine = self.engine
        if len(self._pairs_drive) < 2:
            engine.finish_routine(
                False, EventCode.phi_failed, "phi calibration failed: the mosaic did not track the calibration scans"
            )
            return
        fit = fit_image_to_drive(np.array(self._pairs_drive), np.array(self._pairs_image))
        limit_um = engine.settings.calibration_max_residual_um
        if fit.residual_um > limit_um:
            engine.finish_routine(
                False,
                EventCode.phi_rejected,
                f"phi calibration refused: the scans disagree by {fit.residual_um:.1f} um "
                f"(limit {limit_um:g} um); is the specimen moving?",
                phi_deg=fit.phi_deg,
                residual_um=fit.residual_um,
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
        )
