"""The whole configuration file (config/endoscan.toml): the instrument plus each device's section, and its loader.

The engine reads only the instrument (engine.config.InstrumentConfig); each driver package owns the model of its
device's section (drivers.canopen.config, drivers.daq.config, drivers.cameras.config, drivers.sim.config). Which
driver backs each device ([devices]) is the composition root's choice, so its model is here. Every model forbids
unknown keys, so a typo stops start-up with one line naming the file and the key.
"""

from __future__ import annotations

import tomllib
from enum import Enum
from pathlib import Path
from typing import Any

from pydantic import model_validator

from drivers.cameras.config import CameraConfig
from drivers.canopen.config import CanConfig
from drivers.daq.config import DaqConfig
from drivers.sim.config import SimulationConfig
from engine.config import ConfigError, InstrumentConfig, Strict, parse_model

DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / "config" / "endoscan.toml"


class Backend(str, Enum):
    SIM = "sim"
    CANOPEN = "canopen"
    NIDAQ = "nidaq"
    REPLAY = "replay"
    GENICAM = "genicam"
    OPENCV = "opencv"
    DAQ_TRIGGER = "daq_trigger"


class DevicesConfig(Strict):
    """Which driver backs each device; the simulated instrument is the embedded default."""

    motors: Backend = Backend.SIM
    daq: Backend = Backend.SIM
    camera: Backend = Backend.SIM
    laser: Backend = Backend.SIM

    @model_validator(mode="after")
    def _backends_fit_devices(self) -> DevicesConfig:
        for device, backend in self:
            if backend not in DEVICE_BACKENDS[device]:
                choices = ", ".join(choice.value for choice in DEVICE_BACKENDS[device])
                raise ValueError(f"{device}: backend {backend.value!r} cannot drive it; one of: {choices}")
        return self


#: The backends that can drive each device of DevicesConfig.
DEVICE_BACKENDS: dict[str, tuple[Backend, ...]] = {
    "motors": (Backend.SIM, Backend.CANOPEN),
    "daq": (Backend.SIM, Backend.NIDAQ),
    "camera": (Backend.SIM, Backend.REPLAY, Backend.OPENCV, Backend.GENICAM),
    "laser": (Backend.SIM, Backend.DAQ_TRIGGER),
}


class EndoscanConfig(InstrumentConfig):
    """The configuration file: the instrument the engine reads, and the devices' sections its drivers read."""

    devices: DevicesConfig = DevicesConfig()
    can: CanConfig = CanConfig()
    daq: DaqConfig = DaqConfig()
    camera: CameraConfig = CameraConfig()
    simulation: SimulationConfig = SimulationConfig()

    @model_validator(mode="after")
    def _camera_named_once(self) -> EndoscanConfig:
        # devices.camera picks the backend, camera.kind describes its source: two names for one camera must agree.
        if self.devices.camera.value != self.camera.kind.value:
            raise ValueError(
                f"devices.camera is {self.devices.camera.value!r} but camera.kind is "
                f"{self.camera.kind.value!r}: they name the same camera and must agree"
            )
        return self


def parse_config(data: dict[str, Any], source: Path | str = "<config>") -> EndoscanConfig:
    """Validate a configuration mapping; errors become one-line ConfigError naming source and key."""
    return parse_model(EndoscanConfig, data, source)


def load_config(path: Path | str | None = None) -> EndoscanConfig:
    """Load and validate a TOML configuration file (the shipped default when path is None)."""
    config_path = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    try:
        text = config_path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{config_path}: file not found") from None
    except OSError as error:
        raise ConfigError(f"{config_path}: cannot read: {error.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{config_path}: not valid TOML: {error}") from None
    return parse_config(data, config_path)
