"""Scan plans and the trajectories they expand to.

Plans are data: a ScanPlan says what to scan (pattern, size, centre, speed); build_trajectory turns it into probe-tip
setpoints (drive frame, um) sampled in time at the point rate, and check_workspace / plan_figures let a plan be
validated and dry-run (length, duration, area, overlap) before anything moves.

Every pattern moves at constant speed along its path, because the mosaic's frame-to-frame overlap, the motion blur
and the tissue drag all depend on speed: a pattern is a path parametrised by arc length s, and the trajectory samples
it at s_i = i * speed / point_rate (plus the exact end point).

- linear: the paper's (x_vc + i u_s / f_s, y_vc), i = 0..n_p, rotated by angle_deg (measured from +x towards +y) and
  centred on (centre_x_um, centre_y_um): the line runs from centre - length/2 to centre + length/2.
- raster: boustrophedon lines along x, pitch apart, joined by semicircular turns of diameter pitch (constant speed,
  curvature at most 2 / pitch, no corners). The whole path, turns included, fits width_um x height_um centred on the
  centre: the straight parts are width - pitch long, and the lines span the largest multiple of the pitch that fits
  in height_um.
- spiral: Archimedean r = b theta, b = pitch / (2 pi), from the centre out to radius diameter / 2, sampled equally
  along the exact arc length s(theta) = b/2 [theta sqrt(1 + theta^2) + asinh(theta)], inverted by Newton's method,
  so the spacing is uniform from the first turn on (the paper's approximate arc length was not, near the centre).
  In the drive frame (y down) it turns clockwise on screen.

Default pitch: 2/3 of the probe's field of view (160 um for the 240 um probes). Neighbouring turns / lines then
overlap by a third of the FoV (80 um, 40 um each side), more than the instrument's worst positioning error (30 um in
the paper's tracking), so tissue drag and positioning error do not open gaps between turns, and the mosaic keeps a
band shared by neighbouring turns. It also reproduces the paper's scan times: a 1.1 mm spiral at 1 mm/s takes 6 s
(the paper: about 1 mm in about 7 s).

Over 400 lines because the three patterns, their exact arc-length sampling, the workspace check and the dry-run
figures are one contract (a plan is valid exactly when its trajectory is), kept together so a change to a pattern
cannot skip its check.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import ArrayLike
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator
from pydantic_core import PydanticCustomError

from engine.config import InstrumentConfig, ProbeProfile, WorkspaceConfig, validation_error_line
from engine.input_numbers import FiniteNumber
from engine.json_types import JsonDict

DEFAULT_PITCH_FOV_FRACTION = 2.0 / 3.0
MAX_POINTS = 5_000_000
"""Refuse plans that would need more setpoints than this (83 min at 1 kHz): a slip of the speed, not a scan."""

AREA_GRID_UM = 4.0
_WORKSPACE_TOLERANCE_UM = 1e-6
_NEWTON_TOLERANCE_RAD = 1e-12
_NEWTON_MAX_ITERATIONS = 60


class Pattern(str, Enum):
    SPIRAL = "spiral"
    RASTER = "raster"
    LINEAR = "linear"


# Which patterns each size field belongs to; the others refuse it.
_FIELD_PATTERNS: dict[str, tuple[Pattern, ...]] = {
    "diameter_um": (Pattern.SPIRAL,),
    "width_um": (Pattern.RASTER,),
    "height_um": (Pattern.RASTER,),
    "length_um": (Pattern.LINEAR,),
    "angle_deg": (Pattern.LINEAR,),
    "pitch_um": (Pattern.SPIRAL, Pattern.RASTER),
}
_REQUIRED_FIELDS = {"diameter_um", "width_um", "height_um", "length_um"}


class PlanError(ValueError):
    """A plan that cannot be built or run; the message is one line naming the field or the point at fault."""


class WorkspaceViolation(PlanError):
    """A trajectory that leaves the linear workspace; the message names the first offending point and the limit."""


class ScanPlan(BaseModel):
    """One scan, as data. Sizes and positions in um (drive frame), speeds in um/s.

    Each pattern takes its own size fields (spiral: diameter_um; raster: width_um, height_um; linear: length_um and
    optionally angle_deg) and refuses the others, so a mistyped plan fails naming the field instead of scanning
    something else. pitch_um and point_rate_hz left as None take the probe's default pitch and the DAQ rate.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    pattern: Pattern
    centre_x_um: FiniteNumber = Field(0.0, ge=-5000, le=5000)
    centre_y_um: FiniteNumber = Field(0.0, ge=-5000, le=5000)
    diameter_um: FiniteNumber | None = Field(None, gt=0, le=10_000, validate_default=True)
    width_um: FiniteNumber | None = Field(None, gt=0, le=10_000, validate_default=True)
    height_um: FiniteNumber | None = Field(None, gt=0, le=10_000, validate_default=True)
    length_um: FiniteNumber | None = Field(None, gt=0, le=10_000, validate_default=True)
    angle_deg: FiniteNumber | None = Field(None, ge=-360, le=360, validate_default=True)
    speed_um_s: FiniteNumber = Field(1000.0, gt=0, le=5000)
    pitch_um: FiniteNumber | None = Field(None, gt=0, le=5000, validate_default=True)
    point_rate_hz: FiniteNumber | None = Field(None, gt=0, le=100_000)
    servo: bool = True

    @field_validator(*_FIELD_PATTERNS, mode="after")
    @classmethod
    def _field_fits_pattern(cls, value: float | None, info: ValidationInfo) -> float | None:
        pattern = info.data.get("pattern")
        name = info.field_name
        if pattern is None or name is None:
            return value
        if value is None and name in _REQUIRED_FIELDS and pattern in _FIELD_PATTERNS[name]:
            raise PydanticCustomError(
                "plan_field_required", "required for a {pattern} plan", {"pattern": pattern.value}
            )
        if value is not None and pattern not in _FIELD_PATTERNS[name]:
            raise PydanticCustomError(
                "plan_field_not_applicable", "does not apply to a {pattern} plan", {"pattern": pattern.value}
            )
        return value


def parse_plan(data: Mapping[str, object]) -> ScanPlan:
    """Validate a plan mapping (from a request or a file); errors become one PlanError line naming the field."""
    try:
        return ScanPlan.model_validate(dict(data))
    except ValidationError as error:
        raise PlanError(validation_error_line(error, top_level="plan", unknown="unknown field")) from None


# --- paths parametrised by arc length --------------------------------------------------------------------------


class _Path(Protocol):
    length_um: float

    def at(self, s_um: np.ndarray) -> np.ndarray:
        """Positions (N, 2) at arc lengths s_um (N,), relative to the plan centre."""
        ...


class _LinePath:
    def __init__(self, length_um: float, angle_deg: float) -> None:
        self.length_um = length_um
        angle = math.radians(angle_deg)
        self._direction = np.array([math.cos(angle), math.sin(angle)])

    def at(self, s_um: np.ndarray) -> np.ndarray:
        return (s_um - self.length_um / 2.0)[:, None] * self._direction


class _RasterPath:
    """Lines along x, left to right first, top line first (y down), joined by semicircles of diameter pitch."""

    def __init__(self, width_um: float, height_um: float, pitch_um: float) -> None:
        if width_um <= pitch_um:
            raise PlanError(
                f"width_um: {width_um:g} um leaves no straight line between turns of diameter "
                f"pitch_um = {pitch_um:g} um (it must exceed the pitch)"
            )
        self._lines = int(math.floor(height_um / pitch_um + 1e-9)) + 1
        self._straight_um = width_um - pitch_um
        self._radius_um = pitch_um / 2.0
        self._pitch_um = pitch_um
        self._period_um = self._straight_um + math.pi * self._radius_um
        self.length_um = self._lines * self._straight_um + (self._lines - 1) * math.pi * self._radius_um

    def at(self, s_um: np.ndarray) -> np.ndarray:
        line = np.minimum(np.floor(s_um / self._period_um), self._lines - 1)
        local = s_um - line * self._period_um
        direction = np.where(line % 2 == 0, 1.0, -1.0)
        y_line = (line - (self._lines - 1) / 2.0) * self._pitch_um
        on_line = local <= self._straight_um
        x_straight = direction * (local - self._straight_um / 2.0)
        phi = -math.pi / 2.0 + direction * (local - self._straight_um) / self._radius_um
        x_turn = direction * self._straight_um / 2.0 + self._radius_um * np.cos(phi)
        y_turn = y_line + self._radius_um + self._radius_um * np.sin(phi)
        return np.stack([np.where(on_line, x_straight, x_turn), np.where(on_line, y_line, y_turn)], axis=-1)


def spiral_arc_length_um(theta_rad: ArrayLike, pitch_um: float) -> np.ndarray:
    """Exact arc length of r = b theta from the centre, b = pitch / (2 pi)."""
    theta = np.asarray(theta_rad, dtype=float)
    b = pitch_um / (2.0 * math.pi)
    return b / 2.0 * (theta * np.sqrt(1.0 + theta * theta) + np.arcsinh(theta))


class _SpiralPath:
    def __init__(self, radius_um: float, pitch_um: float) -> None:
        self._pitch_um = pitch_um
        self._b_um = pitch_um / (2.0 * math.pi)
        self._theta_max = radius_um / self._b_um
        self.length_um = float(spiral_arc_length_um(self._theta_max, pitch_um))

    def theta_at(self, s_um: np.ndarray) -> np.ndarray:
        """Invert s(theta) by Newton's method (s is convex, so starting above the root, at sqrt(2 s / b) >= theta,
        the iterates decrease monotonically onto it)."""
        theta = np.sqrt(2.0 * s_um / self._b_um)
        for _ in range(_NEWTON_MAX_ITERATIONS):
            step = (spiral_arc_length_um(theta, self._pitch_um) - s_um) / (self._b_um * np.sqrt(1.0 + theta * theta))
            theta = theta - step
            if np.abs(step).max(initial=0.0) < _NEWTON_TOLERANCE_RAD:
                break
        return np.minimum(theta, self._theta_max)

    def at(self, s_um: np.ndarray) -> np.ndarray:
        theta = self.theta_at(s_um)
        r = self._b_um * theta
        return np.stack([r * np.cos(theta), r * np.sin(theta)], axis=-1)


# --- trajectories -----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Timed tip setpoints: t_s (N,) from 0, xy_um (N, 2) in the drive frame; read-only arrays.

    plan is the plan with its defaults resolved (pitch_um, point_rate_hz filled in), so it describes exactly what was
    built.
    """

    t_s: np.ndarray
    xy_um: np.ndarray
    plan: ScanPlan
    point_rate_hz: float

    def __post_init__(self) -> None:
        if self.t_s.ndim != 1 or self.xy_um.shape != (len(self.t_s), 2) or len(self.t_s) < 2:
            raise ValueError(
                f"a trajectory needs t_s (N,) and xy_um (N, 2), N >= 2; got {self.t_s.shape} and {self.xy_um.shape}"
            )
        self.t_s.setflags(write=False)
        self.xy_um.setflags(write=False)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    @property
    def length_um(self) -> float:
        return float(np.linalg.norm(np.diff(self.xy_um, axis=0), axis=1).sum())

    def position_at(self, t_s: ArrayLike) -> np.ndarray:
        """Setpoint at time(s) t_s by linear interpolation, held at the ends: (2,) for a scalar, (..., 2) else."""
        t = np.asarray(t_s, dtype=float)
        return np.stack([np.interp(t, self.t_s, self.xy_um[:, 0]), np.interp(t, self.t_s, self.xy_um[:, 1])], -1)

    def nearest_index(self, t_s: ArrayLike) -> int | np.ndarray:
        """Index of the planned point nearest in time to t_s (an int for a scalar, an array otherwise)."""
        t = np.asarray(t_s, dtype=float)
        right = np.clip(np.searchsorted(self.t_s, t), 1, len(self.t_s) - 1)
        left = right - 1
        index = np.where(t - self.t_s[left] <= self.t_s[right] - t, left, right)
        return int(index) if index.ndim == 0 else index


def default_pitch_um(probe: ProbeProfile) -> float:
    return DEFAULT_PITCH_FOV_FRACTION * probe.fov_um


def _given(value: float | None, name: str) -> float:
    """A field that the plan's validation requires for its pattern, or that build_trajectory has resolved."""
    if value is None:
        raise PlanError(f"{name}: required")
    return value


def _path_for(plan: ScanPlan) -> _Path:
    if plan.pattern is Pattern.LINEAR:
        return _LinePath(_given(plan.length_um, "length_um"), plan.angle_deg or 0.0)
    if plan.pattern is Pattern.RASTER:
        return _RasterPath(
            _given(plan.width_um, "width_um"), _given(plan.height_um, "height_um"), _given(plan.pitch_um, "pitch_um")
        )
    return _SpiralPath(_given(plan.diameter_um, "diameter_um") / 2.0, _given(plan.pitch_um, "pitch_um"))


def build_trajectory(plan: ScanPlan, config: InstrumentConfig) -> Trajectory:
    """Expand a plan into setpoints at constant speed, sampled at the plan's point rate (default: the DAQ rate)."""
    updates: dict[str, float] = {}
    if plan.point_rate_hz is None:
        updates["point_rate_hz"] = config.rates.daq_hz
    if plan.pitch_um is None and plan.pattern is not Pattern.LINEAR:
        updates["pitch_um"] = default_pitch_um(config.active_probe)
    resolved = plan.model_copy(update=updates)
    path = _path_for(resolved)
    point_rate_hz = _given(resolved.point_rate_hz, "point_rate_hz")
    step_um = resolved.speed_um_s / point_rate_hz
    steps = int(math.floor(path.length_um / step_um + 1e-9))
    if steps + 2 > MAX_POINTS:
        raise PlanError(
            f"speed_um_s: {resolved.speed_um_s:g} um/s over {path.length_um / 1e3:.1f} mm at "
            f"{point_rate_hz:g} Hz needs {steps + 1} points, more than {MAX_POINTS}"
        )
    s_um = np.arange(steps + 1) * step_um
    if path.length_um - s_um[-1] > 1e-9 * max(path.length_um, 1.0):
        s_um = np.append(s_um, path.length_um)
    xy_um = path.at(s_um) + np.array([resolved.centre_x_um, resolved.centre_y_um])
    return Trajectory(t_s=s_um / resolved.speed_um_s, xy_um=xy_um, plan=resolved, point_rate_hz=float(point_rate_hz))


def check_workspace(trajectory: Trajectory, workspace: WorkspaceConfig) -> None:
    """Refuse a trajectory that leaves the linear workspace, naming its first offending point and the limit."""
    xy = trajectory.xy_um
    limits = np.array([workspace.half_width_x_um, workspace.half_width_y_um])
    outside = np.abs(xy) > limits + _WORKSPACE_TOLERANCE_UM
    if not outside.any():
        return
    index = int(np.argmax(outside.any(axis=1)))
    axis = 0 if outside[index, 0] else 1
    x, y = xy[index]
    raise WorkspaceViolation(
        f"point {index} (t={trajectory.t_s[index]:.3f} s, x={x:.1f} um, y={y:.1f} um) leaves "
        f"the linear workspace: |{'xy'[axis]}| <= {limits[axis]:g} um"
    )


# --- dry-run figures --------------------------------------------------------------------------------------------


def disc_overlap_fraction(shift_um: float, diameter_um: float) -> float:
    """Shared area of two equal discs whose centres are shift_um apart, as a fraction of one disc."""
    ratio = abs(shift_um) / diameter_um
    if ratio >= 1.0:
        return 0.0
    return 2.0 / math.pi * (math.acos(ratio) - ratio * math.sqrt(1.0 - ratio * ratio))


def swept_area_mm2(xy_um: np.ndarray, fov_um: float, grid_um: float = AREA_GRID_UM) -> float:
    """Area covered by a disc of diameter fov_um moved along the polyline xy_um (mm^2).

    The path is drawn one cell wide on a grid_um grid and OpenCV's exact Euclidean distance transform gives each
    cell's distance d to it; a cell counts for clip(r + 1/2 - d, 0, 1) of its area (r the FoV radius in cells), the
    antialiasing estimate that keeps a band of width 2r from counting 2r + 1 rows. Accurate to about 1 % at 4 um.
    """
    radius_px = fov_um / 2.0 / grid_um
    margin_um = fov_um / 2.0 + 2.0 * grid_um
    origin = xy_um.min(axis=0) - margin_um
    size = np.ceil((xy_um.max(axis=0) + margin_um - origin) / grid_um).astype(int) + 1
    # The polyline only needs a vertex every half cell; fewer vertices keep the drawing fast for long scans.
    arc_um = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy_um, axis=0), axis=1))])
    first_in_cell = np.flatnonzero(np.diff(np.floor(arc_um / (grid_um / 2.0)), prepend=-1.0) > 0)
    keep = np.union1d(first_in_cell, [len(xy_um) - 1])
    subpixel_bits = 4
    points = np.round((xy_um[keep] - origin) / grid_um * (1 << subpixel_bits)).astype(np.int32)
    canvas = np.full((size[1], size[0]), 255, dtype=np.uint8)
    cv2.polylines(
        canvas,
        [points.reshape(-1, 1, 2)],
        isClosed=False,
        color=0,
        thickness=1,
        lineType=cv2.LINE_8,
        shift=subpixel_bits,
    )
    distance_px = cv2.distanceTransform(canvas, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    coverage = np.clip(radius_px + 0.5 - distance_px, 0.0, 1.0)
    return float(coverage.sum(dtype=np.float64)) * grid_um**2 * 1e-6


@dataclass(frozen=True)
class PlanFigures:
    """What a plan will do, before it runs."""

    pattern: str
    points: int
    length_um: float
    duration_s: float
    area_mm2: float
    frame_to_frame_overlap: float
    turn_to_turn_overlap: float | None
    pitch_um: float | None
    fov_um: float
    speed_um_s: float

    def to_dict(self) -> JsonDict:
        return {
            "pattern": self.pattern,
            "points": self.points,
            "length_um": self.length_um,
            "duration_s": self.duration_s,
            "area_mm2": self.area_mm2,
            "overlap": {"frame_to_frame": self.frame_to_frame_overlap, "turn_to_turn": self.turn_to_turn_overlap},
            "pitch_um": self.pitch_um,
            "fov_um": self.fov_um,
            "speed_um_s": self.speed_um_s,
        }


def plan_figures(trajectory: Trajectory, probe: ProbeProfile) -> PlanFigures:
    """Length, duration, covered area and overlaps of a trajectory imaged through probe.

    frame_to_frame: shared area of two consecutive frames' FoV discs (one frame period apart at the plan speed).
    turn_to_turn: (FoV - pitch) / FoV between neighbouring spiral turns or raster lines (negative: a gap);
    None for a linear scan. A spiral stops where its last turn reaches the radius, so its area lies between
    pi (R - pitch + FoV/2)^2 and pi (R + FoV/2)^2 (1.12 mm^2 for a 1.1 mm spiral with the 240 um probe).
    """
    plan = trajectory.plan
    pitch_um = plan.pitch_um if plan.pattern is not Pattern.LINEAR else None
    return PlanFigures(
        pattern=plan.pattern.value,
        points=len(trajectory.t_s),
        length_um=trajectory.length_um,
        duration_s=trajectory.duration_s,
        area_mm2=swept_area_mm2(trajectory.xy_um, probe.fov_um),
        frame_to_frame_overlap=disc_overlap_fraction(plan.speed_um_s / probe.fps, probe.fov_um),
        turn_to_turn_overlap=None if pitch_um is None else (probe.fov_um - pitch_um) / probe.fov_um,
        pitch_um=pitch_um,
        fov_um=probe.fov_um,
        speed_um_s=plan.speed_um_s,
    )
