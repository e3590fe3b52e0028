"""Request bodies of the REST API. Every model forbids unknown fields, so a mistyped field is a 422 naming it
instead of being ignored. Types are checked here (FastAPI's 422; numbers are finite and never coerced from a bool or
a string); limits that depend on the instrument (sizes, speeds, the workspace, the laser's reach) are checked by the
engine (422 invalid_plan, target_out_of_reach or target_not_imaged naming the field and the limit)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from engine.input_numbers import FiniteNumber
from engine.trajectory import Pattern

TARGET_LIMIT_UM = 10_000.0
"""No mosaic reaches 10 mm from its origin: the workspace is 3.7 mm across."""


class Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PlanRequest(Body):
    """A scan plan. Sizes and centre in um (drive frame), speed in um/s; unset sizes take the pattern's need,
    unset pitch the probe's default (2/3 of the field of view)."""

    pattern: Pattern
    diameter_um: FiniteNumber | None = Field(None, description="spiral")
    width_um: FiniteNumber | None = Field(None, description="raster")
    height_um: FiniteNumber | None = Field(None, description="raster")
    length_um: FiniteNumber | None = Field(None, description="linear")
    angle_deg: FiniteNumber | None = Field(None, description="linear, from +x towards +y")
    pitch_um: FiniteNumber | None = Field(None, description="spiral and raster")
    speed_um_s: FiniteNumber = 1000.0
    centre_um: tuple[FiniteNumber, FiniteNumber] = (0.0, 0.0)
    servo: bool = Field(True, strict=True)

    def plan_fields(self) -> dict:
        """The engine's ScanPlan fields (engine.trajectory.parse_plan validates them)."""
        fields = self.model_dump(exclude={"centre_um"}, exclude_none=True, mode="json")
        fields["centre_x_um"], fields["centre_y_um"] = self.centre_um
        return fields


class StartScanById(Body):
    plan_id: str = Field(description="from POST /api/plans")


class LeaseRequest(Body):
    force: bool = Field(False, description="a surgeon takes the lease over from its holder")


class LaserTarget(Body):
    """A point of the latest mosaic (mosaic frame, um). The bounds here only keep absurd numbers out; whether the
    fibre can reach the point, and whether the mosaic holds imaged tissue there, are the engine's checks (422
    target_out_of_reach naming the workspace, 422 target_not_imaged)."""

    x_um: FiniteNumber = Field(ge=-TARGET_LIMIT_UM, le=TARGET_LIMIT_UM)
    y_um: FiniteNumber = Field(ge=-TARGET_LIMIT_UM, le=TARGET_LIMIT_UM)
    scan_id: int | None = Field(None, description="the scan whose mosaic the point is on (the latest one)")


class SimProbe(Body):
    lifted: bool = Field(description="lifted off the tissue (for the darkfield background) or resting on it")


class SimStage(Body):
    moving: bool = Field(description="the simulated specimen stage's random motion (keep it still for phi)")


class TicketRequest(Body):
    """The one path a ticket is for: /ws/state, /ws/telemetry, /ws/images or /api/scans/ID/FILE (a result file)."""

    path: str = Field(max_length=200)
