"""Building the non-simulated cameras from their configuration (engine.config.CameraConfig, the [camera] section).

The simulated camera needs the simulated world, so the composition root builds it; every other kind is built here
from its configuration alone.
"""

from __future__ import annotations

from drivers.cameras.genicam import GenICamCamera
from drivers.cameras.opencv_camera import OpenCvCamera
from drivers.cameras.replay import ReplayCamera
from drivers.interfaces import Camera
from engine.clock import Clock
from engine.config import CameraConfig, CameraKind

__all__ = ["CameraConfig", "CameraKind", "make_camera"]


def make_camera(config: CameraConfig, clock: Clock, probe_um_per_px: float) -> Camera:
    """The configured non-simulated camera; probe_um_per_px is the scale used when the config gives none."""
    um_per_px = config.um_per_px if config.um_per_px is not None else probe_um_per_px
    if config.kind is CameraKind.REPLAY:
        return ReplayCamera(config.path, um_per_px, fps=config.fps, realtime=config.realtime)
    if config.kind is CameraKind.OPENCV:
        return OpenCvCamera(config.device, um_per_px, clock, fps=config.fps)
    if config.kind is CameraKind.GENICAM:
        return GenICamCamera(config.cti_file, um_per_px, clock, fps=config.fps)
    raise ValueError("camera kind 'sim' is built with the simulated instrument, not by make_camera")
