"""How fast a scan may go for the frames the camera actually delivers.

The registration needs each frame to overlap the one before by most of the field of view; the plan's speed assumes
the probe's nominal frame rate. On a busy machine, or with a camera that drops frames, fewer frames arrive, the step
between them grows, and a scan played at the planned speed leaves a mosaic of islands. The pacer turns the frame
interval received into the largest speed that keeps the step within max_step_um, as a factor of the plan's peak
speed for the scan clock (engine.motion.ScanMotion.set_speed_factor): slowed scans keep their mosaic, and say so.

The interval is the median of the last few frame-to-frame intervals (by exposure time), or the time since the last
frame was received when that is longer (so a camera that stops altogether slows the scan to its floor within one
interval; received, not exposed, so the pipeline's own latency is not taken for a missing frame).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from engine.trajectory import Trajectory


def peak_speed_um_s(trajectory: Trajectory) -> float:
    """The fastest the plan moves between two of its set-points (um/s)."""
    steps_um = np.linalg.norm(np.diff(trajectory.xy_um, axis=0), axis=1)
    dt_s = np.diff(trajectory.t_s)
    moving = dt_s > 0
    if not moving.any():
        return 0.0
    return float(np.max(steps_um[moving] / dt_s[moving]))


class ScanPacer:
    """The speed factor (min_factor..1) that keeps a scan's frame-to-frame step within max_step_um."""

    def __init__(self, max_step_um: float, planned_speed_um_s: float, min_factor: float = 0.05, window: int = 9):
        if not (math.isfinite(max_step_um) and max_step_um > 0):
            raise ValueError(f"max_step_um must be a positive number, got {max_step_um!r}")
        if not (0.0 < min_factor <= 1.0):
            raise ValueError(f"min_factor must be in (0, 1], got {min_factor!r}")
        self._max_step_um = float(max_step_um)
        self._planned_speed_um_s = max(float(planned_speed_um_s), 0.0)
        self._min_factor = float(min_factor)
        self._intervals_s: deque[float] = deque(maxlen=window)
        self._last_exposure_s: float | None = None
        self._last_received_s: float | None = None

    def on_frame(self, t_acq_s: float, t_received_s: float) -> None:
        """A frame of the scan was processed: its exposure time and when the engine had its estimate."""
        if self._last_exposure_s is not None and t_acq_s > self._last_exposure_s:
            self._intervals_s.append(t_acq_s - self._last_exposure_s)
        self._last_exposure_s = t_acq_s
        self._last_received_s = t_received_s

    def resume(self, t_s: float) -> None:
        """The scan resumes after a pause: the frames it did not take while paused are not missing ones."""
        self._last_exposure_s = None
        if self._last_received_s is not None:
            self._last_received_s = t_s

    def frame_interval_s(self, t_s: float) -> float | None:
        """The frame interval the scan is getting now, or None before two frames."""
        if not self._intervals_s or self._last_received_s is None:
            return None
        return max(float(np.median(self._intervals_s)), t_s - self._last_received_s)

    def factor(self, t_s: float) -> float:
        """The speed factor for now: 1 while the frames keep up with the plan."""
        interval_s = self.frame_interval_s(t_s)
        if interval_s is None or self._planned_speed_um_s <= 0:
            return 1.0
        allowed_um_s = self._max_step_um / interval_s
        return float(min(1.0, max(self._min_factor, allowed_um_s / self._planned_speed_um_s)))
