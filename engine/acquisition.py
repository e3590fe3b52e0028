"""Camera frames through the image pipeline and the mosaicker to the servo: what happens to each frame.

A frame goes to the calibration routine that wants raw frames (the darkfield background), or else to the mosaicker,
which places it (its insertion into the mosaic deferred until the servo has its correction, so the correction never
waits for the mosaic), then to the running scan's record and the visual servo, and to the consumers of live frames and
mosaic updates. The control loop sees none of this except through the servo's correction ramp and the newest estimate.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable

import numpy as np

from engine.calibration_routines import CalibrationRoutine
from engine.clock import Clock
from engine.engine_devices import EngineDevices
from engine.imaging import ImagingPipeline
from engine.instrument_state import InstrumentState, InstrumentStateMachine
from engine.mosaic import Mosaic
from engine.mosaicker import FrameEstimate, Mosaicker
from engine.motion_control import MotionControl
from engine.ports import Frame
from engine.position_filter import vision_variance_um2
from engine.publish import Topic
from engine.scan_controller import ScanController
from engine.scan_record import ScanStatus
from engine.servo import ImageToDrive
from engine.telemetry import MosaicUpdate
from engine.vision_process import ProcessMosaicker

log = logging.getLogger(__name__)

S = InstrumentState

_FRAME_RATE_WINDOW = 120
_DELAY_WINDOW = 5000


class Acquisition:
    """Owns the imaging pipeline and mosaicker installed by the background calibration, the image-to-drive map
    installed by the phi calibration, the calibration routine in progress, the newest position estimate (under the
    engine's lock: the control tick records it with each sample) and the frame-rate and delay bookkeeping. Runs on
    the acquisition thread live, on the caller's thread right after each control tick on a VirtualClock."""

    def __init__(
        self,
        clock: Clock,
        devices: EngineDevices,
        motion: MotionControl,
        scans: ScanController,
        state: InstrumentStateMachine,
        frames: Topic[Frame],
        mosaic_updates: Topic[MosaicUpdate],
        max_bridge_frames: int,
        fault: Callable[[str], None],
    ) -> None:
        self._clock = clock
        self._devices = devices
        self._lock: threading.RLock = motion.lock
        self._motion = motion
        self._scans = scans
        self._state = state
        self._frames = frames
        self._mosaic_updates = mosaic_updates
        self._max_bridge_frames = max_bridge_frames
        self._fault = fault
        self.pipeline: ImagingPipeline | None = None
        self.mosaicker: Mosaicker | ProcessMosaicker | None = None
        self.image_to_drive: ImageToDrive | None = None
        self.routine: CalibrationRoutine | None = None
        """The calibration routine in progress: it takes the frames (raw or their estimates), the tick steps it."""
        self.last_estimate: FrameEstimate | None = None
        self.last_estimate_drive_um: np.ndarray | None = None
        self._cmd_at_last_frame_um: np.ndarray | None = None
        self.frames_seen = 0
        self._frame_times: deque[float] = deque(maxlen=_FRAME_RATE_WINDOW)
        self.acquisition_delays_s: deque[float] = deque(maxlen=_DELAY_WINDOW)
        """Per servoed frame: from its acquisition (mid-exposure) to the correction computed from it."""
        self.pipeline_delays_s: deque[float] = deque(maxlen=_DELAY_WINDOW)
        """Per servoed frame: from the camera delivering it to the correction (the console's own share)."""
        self._frame_received_s = 0.0

    def install(self, pipeline: ImagingPipeline, mosaicker: Mosaicker | ProcessMosaicker) -> None:
        """Track with a new pipeline and a fresh mosaicker from the next frame on."""
        self.pipeline = pipeline
        self.mosaicker = mosaicker
        self._cmd_at_last_frame_um = None

    def new_mosaic(self) -> Mosaic:
        """A fresh mosaic for a scan (the scan's gate has made sure a pipeline, and so a mosaicker, is installed)."""
        if self.mosaicker is None:
            raise RuntimeError("a scan needs the imaging pipeline: capture the darkfield background first")
        return self.mosaicker.new_mosaic()

    @property
    def frame_received_s(self) -> float:
        """When the newest frame came from the camera (clock s; 0 before the first)."""
        return self._frame_received_s

    @property
    def frame_rate_hz(self) -> float:
        """Frames per second over the last frames' acquisition times (0 before two frames)."""
        times = self._frame_times
        if len(times) < 2:
            return 0.0
        span = times[-1] - times[0]
        return (len(times) - 1) / span if span > 0 else 0.0

    def poll_camera(self) -> bool:
        """Take the camera's next frame, if there is one, through the pipeline; True if there was one."""
        try:
            frame = self._devices.camera.grab(self._clock.now_s())
        except Exception as error:  # a driver failure of any kind is a fault, never a crash of the loop
            self._fault(f"camera: {error}")
            return False
        if frame is None:
            return False
        self._frame_received_s = self._clock.now_s()
        try:
            self._on_frame(frame)
        except Exception as error:  # the pipeline must never die silently: the instrument stops, with the cause
            log.exception("frame %d could not be processed", frame.seq)
            self._fault(f"image pipeline: {error}")
        return True

    def _on_frame(self, frame: Frame) -> None:
        self.frames_seen += 1
        self._frame_times.append(frame.t_acq_s)
        self._frames.publish(frame)
        routine = self.routine
        if routine is not None and routine.wants_frames:
            routine.on_frame(frame)
            return
        mosaicker = self.mosaicker
        if mosaicker is None:
            return
        commanded_now = self._motion.commanded_at(frame.t_acq_s)
        commanded_shift = None
        if self.image_to_drive is not None and self._cmd_at_last_frame_um is not None and commanded_now is not None:
            commanded_shift = tuple(self.image_to_drive.to_image(commanded_now - self._cmd_at_last_frame_um))
        self._cmd_at_last_frame_um = commanded_now
        scan = self._scans.current
        inserting = scan is not None and scan.status is ScanStatus.running
        estimate = mosaicker.add(frame, commanded_shift, insert=inserting, defer_insert=True)
        to_drive = self.image_to_drive or ImageToDrive(1.0, 0.0)
        est_drive = to_drive.to_drive(estimate.position_um)
        with self._lock:
            self.last_estimate = estimate
            self.last_estimate_drive_um = est_drive
        if routine is not None:
            routine.on_estimate(frame, estimate, commanded_now)
        if inserting and scan is not None:
            variance_um2 = vision_variance_um2(estimate.quality, mosaicker.um_per_px) * to_drive.scale**2
            self._scans.record_estimate(
                scan, frame, estimate, est_drive, variance_um2, calibrated=self.image_to_drive is not None
            )
            now_s = self._clock.now_s()
            self.acquisition_delays_s.append(now_s - frame.t_acq_s)
            self.pipeline_delays_s.append(now_s - self._frame_received_s)
        mosaicker.finish_insert()  # after the servo: the correction does not wait for the mosaic
        if inserting and scan is not None and estimate.accepted:
            self._mosaic_updates.publish(MosaicUpdate(scan_id=scan.scan_id, seq=frame.seq, t_acq_s=frame.t_acq_s))
        # A scan goes on without the camera (its estimate falls back to the kinematics, engine.position_filter, and
        # an event says so); aiming the laser does not: it needs the camera's view of the target.
        if estimate.tracking_lost and self._state.current in (S.moving_to_target, S.laser_armed):
            self._fault(f"registration lost for more than {self._max_bridge_frames} frames")
