"""Typed, strict configuration of the instrument.

The instrument is described as data (config/endoscan.toml). Every model forbids unknown keys and bounds every
number, so a typo or an impossible value stops start-up with one line that names the file and the key instead of
being silently ignored. Defaults reproduce the instrument of the paper (shared/REFERENCE.md).

Axis convention used everywhere in endoscan: the drive frame and every image share one orientation, x to the right
(image column) and y downwards (image row), lengths in micrometres. Probe images are rotated by phi relative to the
drive axes (see engine.servo and engine.probe_calibration).
"""

from __future__ import annotations

import math
import tomllib
from enum import Enum
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / "config" / "endoscan.toml"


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
    def _geometry_consistent(self) -> "TubeConfig":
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
        2000.0, gt=0, le=10_000, description="unloaded tube at (+this, -this), mechanical stops at (-this, +this)")
    edge_blend_um: float = Field(100.0, gt=0, le=2000, description="half width of the soft lift-off / stop transition")

    @model_validator(mode="after")
    def _linear_inside_reachable(self) -> "WorkspaceConfig":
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
    def _bundle_fits(self) -> "ProbeProfile":
        if self.bundle_diameter_px > self.camera_px:
            raise ValueError("bundle_diameter_px must not exceed camera_px")
        return self


class LaserConfig(Strict):
    """Fibre-delivered CO2 laser: one super pulse per firing."""

    mode: str = Field("super_pulse", pattern="^super_pulse$")
    power_w: float = Field(3.0, gt=0, le=20)
    pulse_ms: float = Field(40.0, gt=0, le=1000)
    offset_x_um: float = Field(1000.0, ge=-3000, le=3000, description="laser spot minus probe centre, drive frame")
    offset_y_um: float = Field(0.0, ge=-3000, le=3000)
    arm_timeout_s: float = Field(20.0, gt=0, le=600)
    spot_diameter_um: float = Field(104.0, gt=0, le=2000, description="ablated spot expected on tissue")
    thermal_spread_um: float = Field(50.0, ge=0, le=1000, description="radial thermal damage beyond the spot")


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
    def _backends_fit_devices(self) -> "DevicesConfig":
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


class MechanicsSimConfig(Strict):
    """The simulated servo axes and their imperfections."""

    bandwidth_hz: float = Field(40.0, gt=0.1, le=1000, description="position-loop natural frequency")
    damping: float = Field(0.9, gt=0, le=5)
    max_speed_deg_s: float = Field(900.0, gt=0, description="output-shaft speed limit")
    max_accel_deg_s2: float = Field(40_000.0, gt=0)
    error_median_um: float = Field(10.7, ge=0, le=200, description="repeatable cam/lever error, median over the workspace")
    error_max_um: float = Field(30.0, ge=0, le=500, description="the repeatable error never exceeds this")
    jitter_um: float = Field(0.3, ge=0, le=50, description="non-repeatable error per control tick (RMS)")


class TissueSimConfig(Strict):
    """Probe-tissue interaction: elastic drag of the tissue by contact friction, and an optional moving stage."""

    phantom: str = Field("cells", description="grid, fibres, cells or a path to an image")
    image_um_per_px: float | None = Field(None, gt=0, description="scale of an image phantom")
    drag_gain: float = Field(0.145, ge=0, lt=1, description="fraction of probe motion the tissue follows")
    drag_time_constant_s: float = Field(0.3, gt=0, le=60)
    deformation: bool = True
    disturbance_speed_um_s: float = Field(0.0, ge=0, le=10_000)
    disturbance_range_um: float = Field(0.0, ge=0, le=2000)


class SimulationConfig(Strict):
    seed: int = Field(1, ge=0)
    mechanics: MechanicsSimConfig = MechanicsSimConfig()
    tissue: TissueSimConfig = TissueSimConfig()
    phi_deg: float = Field(12.0, ge=-180, le=180, description="probe rotation in the scanner (unknown to the engine)")
    background_level: float = Field(0.12, ge=0, le=1, description="bundle autofluorescence, fraction of full scale")
    read_noise: float = Field(0.01, ge=0, le=1, description="camera read noise, fraction of full scale")
    dark_offset: float = Field(0.02, ge=0, le=0.5, description="camera black level, fraction of full scale")
    signal_level: float = Field(
        0.75, gt=0, le=2, description="signal of unit fluorescence on an average core, fraction of full scale")
    photons_full_scale: float = Field(800.0, gt=1, description="photo-electrons at full scale (shot noise)")
    exposure_s: float = Field(0.0015, gt=0, le=1, description="effective exposure of a line (motion blur)")
    bit_depth: int = Field(8, ge=8, le=16)


class CanConfig(Strict):
    """The CANopen bus to the two Faulhaber motor controllers (initialisation, power, status; setpoints are analog).

    node_ids[0] drives analog channel 1 (x), node_ids[1] channel 2 (y). The status readback rate is rates.can_status_hz.
    """

    interface: str = Field("virtual", min_length=1, description="python-can interface: virtual, socketcan, pcan, ...")
    channel: str = Field("endoscan", min_length=1)
    bitrate: int = Field(1_000_000, ge=10_000, le=1_000_000)
    node_ids: tuple[Annotated[int, Field(ge=1, le=127)], Annotated[int, Field(ge=1, le=127)]] = (1, 2)
    guard_time_ms: int = Field(50, ge=1, le=65_535, description="node-guarding period (object 0x100C)")
    life_time_factor: int = Field(3, ge=1, le=255, description="missed guards before loss (object 0x100D)")
    response_timeout_s: float = Field(0.5, gt=0, le=30, description="SDO, FAULHABER command and CiA 402 state change")
    bootup_timeout_s: float = Field(3.0, gt=0, le=60, description="boot-up message after NMT reset communication")
    stale_periods: int = Field(10, ge=2, le=10_000, description="missed status periods before the readback is stale")
    log_file: Path | None = Field(None, description="CAN traffic log, .asc or .blf")

    @model_validator(mode="after")
    def _distinct_nodes(self) -> "CanConfig":
        if self.node_ids[0] == self.node_ids[1]:
            raise ValueError("node_ids must be two different node ids")
        return self


# NI-DAQmx physical-channel syntax, checked here so that a typo stops start-up with the key named instead of
# surfacing as a driver error when the first device opens.
_NI_DEVICE = r"[A-Za-z][A-Za-z0-9_-]*"
_NI_AO_CHANNEL = rf"^{_NI_DEVICE}/ao[0-9]+$"
_NI_DIGITAL_LINE = rf"^{_NI_DEVICE}/port[0-9]+/line[0-9]+$"


class DaqConfig(Strict):
    """The DAQ's channel wiring (defaults: the instrument's PCIe-6321 as Dev1)."""

    motor1_ao: str = Field("Dev1/ao0", pattern=_NI_AO_CHANNEL,
                           description="analog set value of motor controller 1")
    motor2_ao: str = Field("Dev1/ao1", pattern=_NI_AO_CHANNEL,
                           description="analog set value of motor controller 2")
    laser_trigger_line: str = Field("Dev1/port0/line0", pattern=_NI_DIGITAL_LINE,
                                    description="digital output to the laser's trigger input (high = emit)")
    laser_enable_line: str = Field("Dev1/port0/line1", pattern=_NI_DIGITAL_LINE,
                                   description="digital input from the laser's hardware enable (interlock)")
    laser_enable_active_high: bool = Field(True, description="False when the enable input is wired active-low")
    io_timeout_s: float = Field(0.01, gt=0, le=10,
                                   description="longest an on-demand write or read may block before it is an error")

    @model_validator(mode="after")
    def _distinct_channels(self) -> DaqConfig:
        if self.motor1_ao == self.motor2_ao:
            raise ValueError(f"motor1_ao and motor2_ao are both {self.motor1_ao!r}: each motor needs its own channel")
        if self.laser_trigger_line == self.laser_enable_line:
            raise ValueError(f"laser_trigger_line and laser_enable_line are both {self.laser_trigger_line!r}: "
                             "a line cannot be both the trigger output and the enable input")
        return self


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
    def _source_matches_kind(self) -> "CameraConfig":
        required = {CameraKind.REPLAY: "path", CameraKind.OPENCV: "device", CameraKind.GENICAM: "cti_file"}
        needed = required.get(self.kind)
        if needed is not None and getattr(self, needed) is None:
            raise ValueError(f"{needed} is required for camera kind {self.kind.value!r}")
        for field_name in required.values():
            if field_name != needed and getattr(self, field_name) is not None:
                raise ValueError(f"{field_name} does not apply to camera kind {self.kind.value!r}")
        return self


class InstrumentConfig(Strict):
    """The whole instrument."""

    tube: TubeConfig = TubeConfig()
    actuator: ActuatorConfig = ActuatorConfig()
    workspace: WorkspaceConfig = WorkspaceConfig()
    rates: RatesConfig = RatesConfig()
    probe: str = Field("gastroflex_uhd", description="key of the probe in use")
    probes: dict[str, ProbeProfile] = Field(default_factory=lambda: dict(DEFAULT_PROBES))
    laser: LaserConfig = LaserConfig()
    devices: DevicesConfig = DevicesConfig()
    can: CanConfig = CanConfig()
    daq: DaqConfig = DaqConfig()
    camera: CameraConfig = CameraConfig()
    simulation: SimulationConfig = SimulationConfig()

    @model_validator(mode="after")
    def _probe_known(self) -> "InstrumentConfig":
        if self.probe not in self.probes:
            raise ValueError(f"probe {self.probe!r} is not one of probes: {sorted(self.probes)}")
        return self

    @model_validator(mode="after")
    def _camera_named_once(self) -> "InstrumentConfig":
        # devices.camera picks the backend, camera.kind describes its source: two names for one camera must agree.
        if self.devices.camera.value != self.camera.kind.value:
            raise ValueError(f"devices.camera is {self.devices.camera.value!r} but camera.kind is "
                             f"{self.camera.kind.value!r}: they name the same camera and must agree")
        return self

    @property
    def active_probe(self) -> ProbeProfile:
        return self.probes[self.probe]


DEFAULT_PROBES: dict[str, ProbeProfile] = {
    "gastroflex_uhd": ProbeProfile(
        label="Gastroflex UHD, 488 nm slit-scanning confocal",
        fov_um=240.0, cores=30_000, core_spacing_um=3.0, magnification=2.5, resolution_um=2.0, fps=120.0,
        camera_px=640, bundle_diameter_px=600.0,
    ),
    "dual_wavelength": ProbeProfile(
        label="Dual-wavelength 488/660 nm slit-scanning system",
        fov_um=240.0, cores=30_000, core_spacing_um=3.0, magnification=2.5, resolution_um=2.0, fps=60.0,
        camera_px=640, bundle_diameter_px=600.0,
    ),
    "endocytoscope": ProbeProfile(
        label="Colour endocytoscope",
        fov_um=600.0, cores=30_000, core_spacing_um=3.0, magnification=1.0, resolution_um=6.0, fps=15.0,
        camera_px=640, bundle_diameter_px=600.0, colour=True,
    ),
}


def validation_error_line(error: ValidationError, top_level: str = "(top level)", unknown: str = "unknown key") -> str:
    """A pydantic error as one line, "key: message (and N more)": every strict model in endoscan reports this way."""
    first = error.errors()[0]
    key = ".".join(str(part) for part in first["loc"]) or top_level
    message = unknown if first["type"] == "extra_forbidden" else first["msg"]
    more = len(error.errors()) - 1
    return f"{key}: {message}" + (f" (and {more} more)" if more else "")


def parse_config(data: dict, source: Path | str = "<config>") -> InstrumentConfig:
    """Validate a configuration mapping; errors become one-line ConfigError naming source and key."""
    try:
        return InstrumentConfig.model_validate(data)
    except ValidationError as error:
        raise ConfigError(f"{source}: {validation_error_line(error)}") from None


def load_config(path: Path | str | None = None) -> InstrumentConfig:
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


def second_moment_of_area_mm4(tube: TubeConfig) -> float:
    """I = pi/64 (OD^4 - ID^4), in mm^4."""
    return math.pi / 64.0 * (tube.outer_diameter_mm**4 - tube.inner_diameter_mm**4)
