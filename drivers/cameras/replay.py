"""A recorded sequence played back as a live camera, so the whole engine can run on recorded frames.

Real-time replay keeps the recording's own frame rate against the engine's time: a caller that polls too slowly loses
frames exactly as it would on the instrument, and the loss is counted. Fast replay hands out every frame in turn, for
offline processing where no frame may be skipped.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from drivers.recorded_frames import RecordedFrames, RecordingError
from engine.ports import Frame

log = logging.getLogger(__name__)

# A frame is due when the caller's time reaches its exposure end; this absorbs float rounding of t_s sums.
_DUE_TOLERANCE_S = 1e-9


def recording_fps(recording: RecordedFrames) -> float | None:
    """The frame rate a recording states: meta.json beside it (as `endoscan sim record` writes), else the video's."""
    folder = recording.path if recording.path.is_dir() else recording.path.parent
    meta_path = folder / "meta.json"
    if meta_path.is_file():
        try:
            value = json.loads(meta_path.read_text()).get("fps")
        except (json.JSONDecodeError, AttributeError) as error:
            raise RecordingError(f"{meta_path}: not a readable meta.json ({error})") from None
        if value is not None:
            return float(value)
    return getattr(recording, "video_fps", None)


class ReplayCamera:
    """Frames of a recording, with the timing of a camera started at the first grab.

    Frame k's exposure ends (k + 1) / fps after the first grab and its timestamp is the middle of that period, so
    seq is the frame's index in the recording and a dropped frame shows as a gap in seq. The recording is read lazily:
    only the frame being handed out is in memory.
    """

    def __init__(self, path: Path | str, um_per_px: float, fps: float | None = None, realtime: bool = True) -> None:
        if um_per_px <= 0:
            raise ValueError(f"um_per_px must be positive, got {um_per_px}")
        self._recording = RecordedFrames(path)
        rate_fps = fps if fps is not None else recording_fps(self._recording)
        if rate_fps is None:
            raise RecordingError(f"{self._recording.path}: no frame rate (no meta.json fps and not a video); give fps")
        if not rate_fps > 0:
            raise RecordingError(f"{self._recording.path}: frame rate must be positive, got {rate_fps}")
        self._fps = float(rate_fps)
        self._um_per_px = um_per_px
        self._realtime = realtime
        self._images: Iterator[np.ndarray] = iter(self._recording)
        self._next_index = 0
        self._origin_s: float | None = None
        self.dropped = 0
        self.finished = False

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def frame_count(self) -> int:
        """Frames the recording holds (as its container states them)."""
        return len(self._recording)

    def grab(self, t_s: float) -> Frame | None:
        if self.finished:
            return None
        if self._origin_s is None:
            self._origin_s = t_s
        if self._realtime:
            newest_index = math.floor((t_s - self._origin_s + _DUE_TOLERANCE_S) * self._fps) - 1
            if newest_index < self._next_index:
                return None
        else:
            newest_index = self._next_index
        pixels, index = self._read_up_to(newest_index)
        if pixels is None:
            self.finished = True
            log.info(
                "replay of %s finished after %d frames (%d dropped)",
                self._recording.path,
                self._next_index,
                self.dropped,
            )
            return None
        return Frame(
            seq=index, t_acq_s=self._origin_s + (index + 0.5) / self._fps, pixels=pixels, um_per_px=self._um_per_px
        )

    def _read_up_to(self, newest_index: int) -> tuple[np.ndarray | None, int]:
        """Read on to frame newest_index (or the recording's last), counting the frames passed over as dropped."""
        pixels: np.ndarray | None = None
        index = -1
        while self._next_index <= newest_index:
            image = next(self._images, None)
            if image is None:
                break
            if pixels is not None:
                self.dropped += 1
            pixels, index = image, self._next_index
            self._next_index += 1
        return pixels, index
