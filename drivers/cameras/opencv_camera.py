"""A UVC or other video device read through OpenCV (cv2.VideoCapture).

cv2.VideoCapture.read() blocks until the device has a frame, so a background thread does the reading and keeps only
the newest frame: the engine's grab() never waits on the device and never receives the same frame twice. A video
file given as the device plays at its own rate, as a live device would deliver it.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import cv2
import numpy as np

from drivers.cameras.errors import CameraUnavailableError
from engine.clock import Clock
from engine.ports import Frame

log = logging.getLogger(__name__)

_JOIN_TIMEOUT_S = 2.0


def _to_grey(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image


class _DeviceTimeMap:
    """Device timestamps mapped onto the engine clock at the first frame.

    Backends without timestamps report a constant (often 0), so the first frame whose stamp does not increase
    switches to arrival times for good: a mixture of the two would not be monotonic.
    """

    def __init__(self, device: int | str) -> None:
        self._device = device
        self._offset_s: float | None = None
        self._last_device_s = 0.0
        self._device_stamps = True

    def t_acq_s(self, device_s: float, arrival_s: float) -> float:
        if self._offset_s is None:
            self._offset_s = arrival_s - device_s
        elif self._device_stamps and device_s <= self._last_device_s:
            self._device_stamps = False
            log.info("camera %r: gives no increasing timestamps; frames are stamped on arrival", self._device)
        self._last_device_s = device_s
        return device_s + self._offset_s if self._device_stamps else arrival_s


class OpenCvCamera:
    """The newest frame of an OpenCV capture device, stamped on the engine clock.

    Timestamps come from the device (CAP_PROP_POS_MSEC) when it gives increasing ones, mapped onto the engine clock
    at the first frame; otherwise they are the frame's arrival time. seq counts the frames the device delivered, so
    frames the engine did not take in time show as gaps.
    """

    def __init__(self, device: int | str, um_per_px: float, clock: Clock, fps: float | None = None) -> None:
        """clock must run in real time (RealClock): the device delivers frames in real time."""
        if um_per_px <= 0:
            raise ValueError(f"um_per_px must be positive, got {um_per_px}")
        self._device = device
        self._um_per_px = um_per_px
        self._clock = clock
        self._is_file = isinstance(device, str) and Path(device).is_file()
        self._capture = cv2.VideoCapture(device)
        if not self._capture.isOpened():
            raise CameraUnavailableError(f"camera {device!r}: cannot be opened by OpenCV")
        if fps is not None and not self._is_file:
            self._capture.set(cv2.CAP_PROP_FPS, fps)
        # The rate the device settled on (a file's own rate); a device that reports none runs at the one asked for.
        reported_fps = float(self._capture.get(cv2.CAP_PROP_FPS))
        rate_fps = reported_fps if reported_fps > 0 else fps
        if rate_fps is None or not rate_fps > 0:
            self._capture.release()
            raise CameraUnavailableError(f"camera {device!r}: reports no frame rate; set fps")
        if fps is not None and abs(rate_fps - fps) > 0.01 * fps:
            log.warning("camera %r: runs at %.1f fps, not the %.1f fps asked for", device, rate_fps, fps)
        self._fps = float(rate_fps)
        self._lock = threading.Lock()
        self._newest: Frame | None = None
        self._delivered_seq = -1
        self._ended = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read_loop, name=f"camera-{device}", daemon=True)
        self._thread.start()

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def finished(self) -> bool:
        """A video file given as the device has played to its end and every frame read has been handed out."""
        with self._lock:
            return self._ended and self._is_file and (self._newest is None or self._newest.seq == self._delivered_seq)

    def grab(self, t_s: float) -> Frame | None:
        with self._lock:
            frame = self._newest
            ended = self._ended
            if frame is not None and frame.seq > self._delivered_seq:
                self._delivered_seq = frame.seq
                return frame
        if ended and not self._is_file and not self._stop.is_set():
            raise CameraUnavailableError(f"camera {self._device!r}: stopped delivering frames")
        return None

    def close(self) -> None:
        """Stop the reading thread and release the device."""
        self._stop.set()
        self._thread.join(_JOIN_TIMEOUT_S)
        self._capture.release()

    def _read_loop(self) -> None:
        timestamps = _DeviceTimeMap(self._device)
        seq = 0
        first_arrival_s = 0.0
        while not self._stop.is_set():
            ok, image = self._capture.read()
            if not ok:
                break
            arrival_s = self._clock.now_s()
            if seq == 0:
                first_arrival_s = arrival_s
            t_acq_s = timestamps.t_acq_s(self._capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0, arrival_s)
            if self._is_file:
                self._wait_until(first_arrival_s + seq / self._fps)
            frame = Frame(seq=seq, t_acq_s=t_acq_s, pixels=_to_grey(image), um_per_px=self._um_per_px)
            with self._lock:
                self._newest = frame
            seq += 1
        with self._lock:
            self._ended = True
        log.info("camera %r: reading ended after %d frames", self._device, seq)

    def _wait_until(self, t_s: float) -> None:
        """Hold a file's frame back until its time, so a file plays at its rate instead of all at once."""
        remaining_s = t_s - self._clock.now_s()
        if remaining_s > 0:
            self._stop.wait(remaining_s)
