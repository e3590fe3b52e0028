"""Process-wide settings for a process that runs an Engine, applied by the composition root that builds it.

They are not the engine's to make: they change the whole process (every thread, every library user in it), so the
program that owns the process applies them once, before building the engine.
"""

from __future__ import annotations

import cv2


def use_one_opencv_thread() -> None:
    """One OpenCV thread: the image pipeline then leaves the other core to the 1 kHz control loop, and its results
    are the same bit for bit from run to run (OpenCV's split of the work changes floating-point sums)."""
    cv2.setNumThreads(1)
