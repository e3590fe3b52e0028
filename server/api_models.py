"""Request bodies of the REST API. Every model forbids unknown fields, so a mistyped field is a 422 naming it
instead of being ignored. Types are checked here (FastAPI's 422); limits that depend on the instrument (sizes,
speeds, the workspace) are checked by the engine's plan validation (422 invalid_plan naming the field)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from engine.trajectory import Pattern


class Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PlanRequest(Body):
    """A scan plan. Sizes and centre in um (drive frame), speed in um/s; unset sizes take the pattern's need,
    unset pitch the probe's default (2/3 of the field of view)."""

    pattern: Pattern
    diameter_um: float | None = Field(None, description="spiral")
    width_um: float | None = Field(None, description="raster")
    height_um: float | None = Field(None, description="raster")
    length_um: float | None = Field(None, description="linear")
    angle_deg: float | None = Field(None, description="linear, from +x towards +y")
    pitch_um: float | None = Field(None, description="spiral and raster")
    speed_um_s: float = 1000.0
    centre_um: tuple[float, float] = (0.0, 0.0)
    servo: bool = True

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
    x_um: float
    y_um: float
    scan_id: int | None = Field(None, description="the scan whose mosaic the point is on (the latest one)")


class SimProbe(Body):
    lifted: bool = Field(description="lifted off the tissue (for the darkfield background) or resting on it")


class SimStage(Body):
    moving: bool = Field(description="the simulated specimen stage's random motion (keep it still for phi)")
