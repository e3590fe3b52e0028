"""The simulated instrument's own settings: the [simulation] section of the configuration file.

What the engine must not know (the probe's true rotation phi, the mechanism's repeatable error, tissue drag) is here,
read only by the simulator; the instrument it simulates is engine.config.InstrumentConfig.
"""

from __future__ import annotations

from pydantic import Field

from engine.config import Strict


class MechanicsSimConfig(Strict):
    """The simulated servo axes and their imperfections."""

    bandwidth_hz: float = Field(40.0, gt=0.1, le=1000, description="position-loop natural frequency")
    damping: float = Field(0.9, gt=0, le=5)
    max_speed_deg_s: float = Field(900.0, gt=0, description="output-shaft speed limit")
    max_accel_deg_s2: float = Field(40_000.0, gt=0)
    error_median_um: float = Field(
        10.7, ge=0, le=200, description="repeatable cam/lever error, median over the workspace"
    )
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
        0.75, gt=0, le=2, description="signal of unit fluorescence on an average core, fraction of full scale"
    )
    photons_full_scale: float = Field(800.0, gt=1, description="photo-electrons at full scale (shot noise)")
    exposure_s: float = Field(0.0015, gt=0, le=1, description="effective exposure of a line (motion blur)")
    bit_depth: int = Field(8, ge=8, le=16)
