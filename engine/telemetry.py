"""What the engine publishes and reports, as typed records: telemetry samples, state updates, mosaic updates, status.

The engine's topics (Engine.telemetry, Engine.state_updates, Engine.mosaic_updates) carry these records, so a
consumer in the same process (the server's stream pumps, the 3D view, a test) reads named, typed fields instead of
string keys. Each record that goes over the wire has an as_dict() giving the exact JSON document the console has
always received, so the wire format stays one decision of this module.

Vectors are (x, y) in the drive frame, in um; times are on the engine's clock, in s. The records are frozen
dataclasses (slots, no validation): one telemetry sample is built on the control thread at 60 Hz, where a
validating model would cost more than the sample is worth.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from engine.control_timing import LoopTimingSnapshot
from engine.events import Event
from engine.instrument_state import StateSnapshot
from engine.json_types import JsonDict
from engine.laser_interlock import InterlockStatus
from engine.scan_record import ScanSummary

Pair = tuple[float, float]


@dataclass(frozen=True, slots=True)
class LoopCounters:
    """The 1 kHz loop's counters at the sample (the percentiles are in EngineStatus.loop, computed off the loop)."""

    ticks_run: int
    ticks_missed: int


@dataclass(frozen=True, slots=True)
class Telemetry:
    """One telemetry sample, published every telemetry_hz from the control tick.

    planned_um: where the plan wants the tip; commanded_um: what was sent to the drives (plan plus servo correction);
    measured_um: the encoders' tip; estimated_um: the mosaic's estimate in the drive frame (None before the first
    registered frame). registration_*: of the newest frame (None before one). position_*: the running scan's fused
    estimate (engine.position_filter: the kinematics and the camera), its source ("vision", "fused", "kinematics")
    and its 1-sigma (None outside a scan and before its first registration). scan_id: the current scan, if any.
    """

    t_s: float
    state: str
    desired: str
    planned_um: Pair
    commanded_um: Pair
    measured_um: Pair
    estimated_um: Pair | None
    servo_error_um: Pair
    servo_correction_um: Pair
    registration_quality: float | None
    registration_accepted: bool | None
    position_um: Pair | None
    position_source: str | None
    position_sigma_um: float | None
    frame_rate_hz: float
    loop: LoopCounters
    scan_id: int | None
    laser: InterlockStatus

    def as_dict(self) -> JsonDict:
        """The JSON document of a telemetry message (without its "type"), keys as the console reads them."""
        return {
            "t_s": self.t_s,
            "state": self.state,
            "desired": self.desired,
            "planned_um": self.planned_um,
            "commanded_um": self.commanded_um,
            "measured_um": self.measured_um,
            "estimated_um": self.estimated_um,
            "servo_error_um": self.servo_error_um,
            "servo_correction_um": self.servo_correction_um,
            "registration_quality": self.registration_quality,
            "registration_accepted": self.registration_accepted,
            "position_um": self.position_um,
            "position_source": self.position_source,
            "position_sigma_um": self.position_sigma_um,
            "frame_rate_hz": self.frame_rate_hz,
            "loop": asdict(self.loop),
            "scan_id": self.scan_id,
            "laser": self.laser.as_dict(),
        }


@dataclass(frozen=True, slots=True)
class MosaicUpdate:
    """A frame of scan scan_id was accepted into its mosaic: its tiles have changed."""

    scan_id: int
    seq: int
    t_acq_s: float


@dataclass(frozen=True, slots=True)
class StateUpdate:
    """One event of the log and the state machine's snapshot just after it."""

    event: Event
    state: StateSnapshot


@dataclass(frozen=True, slots=True)
class CalibrationStatus:
    """Which calibrations the engine holds: the darkfield background (with the bundle) and phi."""

    background: bool
    phi: bool
    phi_deg: float | None


@dataclass(frozen=True, slots=True)
class LaserTargetStatus:
    """The laser target as placed on a mosaic (mosaic frame, um) and the scan whose mosaic it is on: the engine
    keeps it, so a console that reloads shows the target the laser is still aimed at, not an empty step."""

    target_um: Pair
    scan_id: int | None


@dataclass(frozen=True, slots=True)
class EngineStatus:
    """Engine.status(): the state, calibration, loop timing, laser, current scan and the laser target, read on the
    caller's thread."""

    state: StateSnapshot
    calibrated: CalibrationStatus
    loop: LoopTimingSnapshot
    laser: InterlockStatus
    scan: ScanSummary | None
    target: LaserTargetStatus | None

    def as_dict(self) -> JsonDict:
        """The JSON document the server sends (its keys are the field names)."""
        return {
            "state": self.state.as_dict(),
            "calibrated": asdict(self.calibrated),
            "loop": self.loop.as_dict(),
            "laser": self.laser.as_dict(),
            "target": None if self.target is None else asdict(self.target),
            "scan": None if self.scan is None else self.scan.as_dict(),
        }
