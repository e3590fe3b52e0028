"""The camera: its configuration (the [camera] section of the configuration file) and the building of the
non-simulated cameras from it.

The simulated camera needs the simulated world, so the composition root builds it; every other kind is built here
from its configuration alone.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path

from pydantic import Field, model_validator

from drivers.cameras.genicam import GenICamCamera
from drivers.cameras.opencv_camera import OpenCvCamera
from drivers.cameras.replay import ReplayCamera
from engine.clock import Clock
from engine.config import Strict
from engine.ports import Camera


class CameraKind(str, Enum):
    SIM = "sim"
    REPLAY = "replay"
    OPENCV = "opencv"
    GENICAM = "genicam"


class CameraConfig(Strict):
    """One camera. fps and um_per_px left unset take the source's own rate and the active probe's scale."""

    kind: CameraKind = CameraKind.SIM
    path: Path | None = Field(None, description="replay: the recording (TIFF stack, folder of images or video)")
    device: int | str | None = Field(None, description="opencv: device index or device/file path")
    cti_file: Path | None = Field(None, description="genicam: the vendor's GenTL producer (.cti)")
    fps: float | None = Field(None, gt=0, le=10_000)
    um_per_px: float | None = Field(None, gt=0, le=100)
    realtime: bool = Field(True, description="replay: at the recording's rate (True) or as fast as possible")

    @model_validator(mode="after")
    def _source_matches_kind(self) -> CameraConfig:
        required = {CameraKind.REPLAY: "path", CameraKind.OPENCV: "device", CameraKind.GENICAM: "cti_file"}
        needed = required.get(self.kind)
        if needed is not None and getattr(self, needed) is None:
            raise ValueError(f"{needed} is required for camera kind {self.kind.value!r}")
        for field_name in required.values():
            if field_name != needed and getattr(self, field_name) is not None:
                raise ValueError(f"{field_name} does not apply to camera kind {self.kind.value!r}")
        return self


def make_camera(config: CameraConfig, clock: Clock, probe_um_per_px: float) -> Camera:
    """The configured non-simulated camera; probe_um_per_px is the scale used when the config gives none."""
    um_per_px = config.um_per_px if config.um_per_px is not None else probe_um_per_px
    if config.kind is CameraKind.SIM:
        raise ValueError("camera kind 'sim' is built with the simulated instrument, not by make_camera")
    if config.kind is CameraKind.REPLAY and config.path is not None:
        return ReplayCamera(config.path, um_per_px, fps=config.fps, realtime=config.realtime)
    if config.kind is CameraKind.OPENCV and config.device is not None:
        return OpenCvCamera(config.device, um_per_px, clock, fps=config.fps)
    if config.kind is CameraKind.GENICAM and config.cti_file is not None:
        return GenICamCamera(config.cti_file, um_per_px, clock, fps=config.fps)
    # Only a model built without validation (model_construct) gets here: validation requires the kind's source.
    raise ValueError(f"camera kind {config.kind.value!r} has no source configured")
