"""Typed, strict configuration of the instrument: what the engine reads (tube, actuator, workspace, rates, probes,
laser, the probe in use).

The instrument is described as data (config/endoscan.toml). Every model forbids unknown keys and bounds every
number, so a typo or an impossible value stops start-up with one line that names the file and the key instead of
being silently ignored. Defaults reproduce the instrument of the paper (shared/REFERENCE.md). The devices' sections
of the same file belong to their drivers (drivers/*/config.py); the composition root (endoscan.configuration)
composes the whole file and loads it.

Axis convention used everywhere in endoscan: the drive frame and every image share one orientation, x to the right
(image column) and y downwards (image row), lengths in micrometres. Probe images are rotated by phi relative to the
drive axes (see engine.servo and engine.probe_calibration).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from engine.json_types import JsonDict


class ConfigError(Exception):
    """A configuration file that cannot be used; the message is one line naming the file and the key."""


class Strict(BaseModel):
    """Base for every configuration model: unknown keys are errors, instances are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


PositiveFloat = Annotated[float, Field(gt=0)]


class TubeConfig(Strict):
    """The steel cantilever tube that carries probe and laser fibre."""

    length_mm: float = Field(58.0, gt=10, le=200, description="cantilever length S_l")
    outer_diameter_mm: float = Field(3.3, gt=0.5, le=10)
    inner_diameter_mm: float = Field(2.7, gt=0.1, le=10)
    elastic_modulus_gpa: float = Field(209.0, gt=1, le=500)
    cam_distance_mm: float = Field(30.0, gt=1, le=200, description="distance a from the clamp to the cam point")

    @model_validator(mode="after")
    def _geometry_consistent(self) -> TubeConfig:
        if self.inner_diameter_mm >= self.outer_diameter_mm:
            raise ValueError("inner_diameter_mm must be smaller than outer_diameter_mm")
        if self.cam_distance_mm >= self.length_mm:
            raise ValueError("cam_distance_mm must be smaller than length_mm")
        return self


class ActuatorConfig(Strict):
    """Motor controller analog-positioning settings and the cam-roller lever geometry.

    The motor-angle scale R (deg/V) follows from the controller settings exactly as in the paper:
    R = 360 / gear_ratio / increments_per_rev * increments_range / voltage_range_v.
    """

    voltage_range_v: float = Field(20.0, gt=0, le=40, description="span of the analog input, -10..+10 V")
    increments_range: int = Field(100_000, gt=0, description="motor increments over the voltage range")
    increments_per_rev: int = Field(3_000, gt=0, description="hall-sensor increments per motor revolution")
    gear_ratio: float = Field(256.0, gt=0)
    lever_length_mm: float = Field(6.7634485, gt=0.5, le=50, description="lever pivot to bearing centre")
    cam_crown_radius_mm: float = Field(500.0, gt=10, le=10_000, description="crown of each cam flank")
    v_limit_v: float = Field(10.0, gt=0, le=20, description="hard clamp on any analog output")

    @property
    def deg_per_v(self) -> float:
        return 360.0 / self.gear_ratio / self.increments_per_rev * self.increments_range / self.voltage_range_v


class WorkspaceConfig(Strict):
    """The linear workspace (drive frame, um, centred on the origin) to which all planned motion is confined."""

    half_width_x_um: float = Field(1850.0, gt=0, le=5000)
    half_width_y_um: float = Field(1850.0, gt=0, le=5000)
    tip_um_per_v: float = Field(664.0, gt=0, description="calibrated voltage-to-tip scale in the linear region")
    reachable_half_width_um: float = Field(
        2000.0, gt=0, le=10_000, description="unloaded tube at (+this, -this), mechanical stops at (-this, +this)"
    )
    edge_blend_um: float = Field(100.0, gt=0, le=2000, description="half width of the soft lift-off / stop transition")

    @model_validator(mode="after")
    def _linear_inside_reachable(self) -> WorkspaceConfig:
        clear_um = self.reachable_half_width_um - self.edge_blend_um
        if clear_um < max(self.half_width_x_um, self.half_width_y_um):
            raise ValueError("reachable_half_width_um - edge_blend_um must be at least the linear half widths")
        return self


class RatesConfig(Strict):
    daq_hz: float = Field(1000.0, ge=100, le=100_000, description="analog setpoint / control-loop rate")
    can_status_hz: float = Field(200.0, gt=0, le=1000, description="motor status readback over CAN")


class ProbeProfile(Strict):
    """One imaging system that fits the tube's channel.

    core_spacing_um is at the bundle; magnification is the distal objective's, so the spacing seen on the tissue is
    core_spacing_um / magnification. The camera geometry describes the frames the camera delivers.
    """

    label: str
    fov_um: float = Field(gt=10, le=5000, description="diameter of the field of view on the tissue")
    cores: int = Field(gt=100, le=1_000_000)
    core_spacing_um: float = Field(gt=0.5, le=50)
    magnification: float = Field(gt=0.1, le=20)
    resolution_um: float = Field(gt=0.1, le=50)
    fps: float = Field(gt=0, le=2000)
    camera_px: int = Field(gt=32, le=4096, description="square camera region of interest, pixels per side")
    bundle_diameter_px: float = Field(gt=16, le=4096)
    colour: bool = False

    @property
    def tissue_core_spacing_um(self) -> float:
        return self.core_spacing_um / self.magnification

    @property
    def um_per_camera_px(self) -> float:
        return self.fov_um / self.bundle_diameter_px

    @property
    def camera_core_spacing_px(self) -> float:
        return self.tissue_core_spacing_um / self.um_per_camera_px

    @model_validator(mode="after")
    def _bundle_fits(self) -> ProbeProfile:
        if self.bundle_diameter_px > self.camera_px:
            raise ValueError("bundle_diameter_px must not exceed camera_px")
        return self


class LaserConfig(Strict):
    """Fibre-delivered CO2 laser: one super pulse per firing."""

    mode: str = Field("super_pulse", pattern="^super_pulse$")
    power_w: float = Field(3.0, gt=0, le=20)
    pulse_ms: float = Field(40.0, gt=0, le=1000)
    watchdog_ms: float = Field(
        100.0,
        ge=10,
        le=1000,
        description="the trigger's hardware watchdog: trigger low and laser latched off when the console has not "
        "fed it for this long",
    )
    offset_x_um: float = Field(1000.0, ge=-3000, le=3000, description="laser spot minus probe centre, drive frame")
    offset_y_um: float = Field(0.0, ge=-3000, le=3000)
    arm_timeout_s: float = Field(20.0, gt=0, le=600)
    spot_diameter_um: float = Field(104.0, gt=0, le=2000, description="ablated spot expected on tissue")
    thermal_spread_um: float = Field(50.0, ge=0, le=1000, description="radial thermal damage beyond the spot")


class InstrumentConfig(Strict):
    """The whole instrument, as the engine sees it. A composed model of the whole configuration file (with the
    devices' sections) is an InstrumentConfig too, so the engine takes either."""

    tube: TubeConfig = TubeConfig()
    actuator: ActuatorConfig = ActuatorConfig()
    workspace: WorkspaceConfig = WorkspaceConfig()
    rates: RatesConfig = RatesConfig()
    probe: str = Field("gastroflex_uhd", description="key of the probe in use")
    probes: dict[str, ProbeProfile] = Field(default_factory=lambda: dict(DEFAULT_PROBES))
    laser: LaserConfig = LaserConfig()

    @model_validator(mode="after")
    def _probe_known(self) -> InstrumentConfig:
        if self.probe not in self.probes:
            raise ValueError(f"probe {self.probe!r} is not one of probes: {sorted(self.probes)}")
        return self

    @property
    def active_probe(self) -> ProbeProfile:
        return self.probes[self.probe]

    def instrument_data(self) -> JsonDict:
        """The instrument's own sections as JSON data, for a child process to parse back into an InstrumentConfig:
        a composed configuration carries sections InstrumentConfig does not accept."""
        return self.model_dump(mode="json", include=set(InstrumentConfig.model_fields))


DEFAULT_PROBES: dict[str, ProbeProfile] = {
    "gastroflex_uhd": ProbeProfile(
        label="Gastroflex UHD, 488 nm slit-scanning confocal",
        fov_um=240.0,
        cores=30_000,
        core_spacing_um=3.0,
        magnification=2.5,
        resolution_um=2.0,
        fps=120.0,
        camera_px=640,
        bundle_diameter_px=600.0,
    ),
    "dual_wavelength": ProbeProfile(
        label="Dual-wavelength 488/660 nm slit-scanning system",
        fov_um=240.0,
        cores=30_000,
        core_spacing_um=3.0,
        magnification=2.5,
        resolution_um=2.0,
        fps=60.0,
        camera_px=640,
        bundle_diameter_px=600.0,
    ),
    "endocytoscope": ProbeProfile(
        label="Colour endocytoscope",
        fov_um=600.0,
        cores=30_000,
        core_spacing_um=3.0,
        magnification=1.0,
        resolution_um=6.0,
        fps=15.0,
        camera_px=640,
        bundle_diameter_px=600.0,
        colour=True,
    ),
}


def validation_error_line(error: ValidationError, top_level: str = "(top level)", unknown: str = "unknown key") -> str:
    """A pydantic error as one line, "key: message (and N more)": every strict model in endoscan reports this way."""
    first = error.errors()[0]
    key = ".".join(str(part) for part in first["loc"]) or top_level
    message = unknown if first["type"] == "extra_forbidden" else first["msg"]
    more = len(error.errors()) - 1
    return f"{key}: {message}" + (f" (and {more} more)" if more else "")


StrictModel = TypeVar("StrictModel", bound=Strict)


def parse_model(model: type[StrictModel], data: Mapping[str, object], source: Path | str) -> StrictModel:
    """Validate a configuration mapping as model; errors become one-line ConfigError naming source and key."""
    try:
        return model.model_validate(data)
    except ValidationError as error:
        raise ConfigError(f"{source}: {validation_error_line(error)}") from None


def second_moment_of_area_mm4(tube: TubeConfig) -> float:
    """I = pi/64 (OD^4 - ID^4), in mm^4."""
    return math.pi / 64.0 * (tube.outer_diameter_mm**4 - tube.inner_diameter_mm**4)
