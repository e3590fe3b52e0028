"""Scan plans, their constant-speed trajectories, the workspace check and the dry-run figures."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from endoscan.configuration import load_config
from engine.config import InstrumentConfig
from engine.trajectory import (
    MAX_POINTS,
    Pattern,
    PlanError,
    ScanPlan,
    WorkspaceViolation,
    build_trajectory,
    check_workspace,
    disc_overlap_fraction,
    parse_plan,
    plan_figures,
    spiral_arc_length_um,
    swept_area_mm2,
)


@pytest.fixture(scope="module")
def config() -> InstrumentConfig:
    return load_config()


def _spacing(xy: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(xy, axis=0), axis=1)


def _turning_curvature_per_um(xy: np.ndarray) -> np.ndarray:
    """Discrete curvature: heading change between consecutive steps over the step length."""
    steps = np.diff(xy, axis=0)
    heading = np.unwrap(np.arctan2(steps[:, 1], steps[:, 0]))
    return np.abs(np.diff(heading)) / np.linalg.norm(steps[1:], axis=1)


def _covered_area_mm2(xy: np.ndarray, fov_um: float, grid_um: float = 2.0) -> float:
    """Independent reference: grid cells within fov/2 of a densely sampled path, by nearest-neighbour search."""
    radius = fov_um / 2
    lo, hi = xy.min(axis=0) - radius - grid_um, xy.max(axis=0) + radius + grid_um
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], grid_um), np.arange(lo[1], hi[1], grid_um))
    distance, _ = cKDTree(xy).query(np.stack([gx.ravel(), gy.ravel()], axis=1), distance_upper_bound=radius + 1)
    return np.count_nonzero(distance <= radius) * grid_um**2 * 1e-6


# --- plans ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"pattern": "spiral"}, "diameter_um: required for a spiral plan"),
        ({"pattern": "raster", "width_um": 1000}, "height_um: required for a raster plan"),
        ({"pattern": "linear"}, "length_um: required for a linear plan"),
        ({"pattern": "spiral", "diameter_um": 1000, "width_um": 500}, "width_um: does not apply to a spiral plan"),
        ({"pattern": "linear", "length_um": 1000, "pitch_um": 100}, "pitch_um: does not apply to a linear plan"),
        (
            {"pattern": "raster", "width_um": 1000, "height_um": 1000, "angle_deg": 30},
            "angle_deg: does not apply to a raster plan",
        ),
        ({"pattern": "spiral", "diameter_um": -5}, "diameter_um: Input should be greater than 0"),
        (
            {"pattern": "spiral", "diameter_um": 1000, "speed_um_s": 6000},
            "speed_um_s: Input should be less than or equal",
        ),
        ({"pattern": "spiral", "diameter_um": 1000, "speed_um_s": 0}, "speed_um_s: Input should be greater than 0"),
        ({"pattern": "spiral", "diameter_um": 1000, "sped_um_s": 10}, "sped_um_s: unknown field"),
        ({"pattern": "circle", "diameter_um": 1000}, "pattern: Input should be 'spiral', 'raster' or 'linear'"),
    ],
)
def test_invalid_plans_are_refused_naming_the_field(data, message) -> None:
    with pytest.raises(PlanError) as raised:
        parse_plan(data)
    assert str(raised.value).startswith(message)


def test_plans_are_immutable_data() -> None:
    plan = ScanPlan(pattern=Pattern.SPIRAL, diameter_um=1000)
    assert plan.speed_um_s == 1000.0 and plan.servo and plan.pitch_um is None
    with pytest.raises(ValueError):
        plan.diameter_um = 2000  # type: ignore[misc]
    assert parse_plan(plan.model_dump(mode="json")) == plan


def test_defaults_are_resolved_into_the_trajectory_plan(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(ScanPlan(pattern=Pattern.SPIRAL, diameter_um=500), config)
    assert trajectory.plan.pitch_um == pytest.approx(160.0)
    assert trajectory.plan.point_rate_hz == trajectory.point_rate_hz == config.rates.daq_hz
    endocytoscope = config.model_copy(update={"probe": "endocytoscope"})
    assert build_trajectory(ScanPlan(pattern=Pattern.SPIRAL, diameter_um=500), endocytoscope).plan.pitch_um == 400.0


# --- linear -----------------------------------------------------------------------------------------------------


def test_linear_scan_is_the_papers_formula_centred_on_the_centre(config: InstrumentConfig) -> None:
    plan = ScanPlan(
        pattern=Pattern.LINEAR, length_um=1200, speed_um_s=800, centre_x_um=100, centre_y_um=-50, point_rate_hz=500
    )
    trajectory = build_trajectory(plan, config)
    i = np.arange(len(trajectory.t_s))
    x_start = 100 - 1200 / 2
    np.testing.assert_allclose(trajectory.xy_um[:, 0], x_start + i * 800 / 500, atol=1e-9)
    np.testing.assert_allclose(trajectory.xy_um[:, 1], -50.0)
    np.testing.assert_allclose(trajectory.t_s, i / 500)
    assert trajectory.xy_um[-1, 0] == pytest.approx(100 + 600)
    assert trajectory.duration_s == pytest.approx(1.5)


def test_linear_scan_rotates_about_the_centre(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(ScanPlan(pattern=Pattern.LINEAR, length_um=1000, angle_deg=30), config)
    direction = np.array([math.cos(math.radians(30)), math.sin(math.radians(30))])
    np.testing.assert_allclose(trajectory.xy_um[0], -500 * direction, atol=1e-9)
    np.testing.assert_allclose(trajectory.xy_um[-1], 500 * direction, atol=1e-9)
    cross = trajectory.xy_um[:, 0] * direction[1] - trajectory.xy_um[:, 1] * direction[0]
    assert np.abs(cross).max() < 1e-9


def test_a_length_off_the_step_grid_still_ends_exactly(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(ScanPlan(pattern=Pattern.LINEAR, length_um=1000.5), config)
    assert trajectory.xy_um[-1, 0] == pytest.approx(500.25)
    spacing = _spacing(trajectory.xy_um)
    np.testing.assert_allclose(spacing[:-1], 1.0)
    assert spacing[-1] == pytest.approx(0.5)


# --- spiral -----------------------------------------------------------------------------------------------------


def test_spiral_points_are_equally_spaced_along_the_arc_from_the_first_turn(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(ScanPlan(pattern=Pattern.SPIRAL, diameter_um=1100, speed_um_s=1000), config)
    spacing = _spacing(trajectory.xy_um)[:-1]
    # Chords of a 1 um arc at the spiral's tightest curvature (4 pi / pitch at the centre) are 0.026 % short.
    assert np.abs(spacing / 1.0 - 1.0).max() < 0.005
    assert np.abs(spacing[:200] - 1.0).max() < 0.005
    speed = _spacing(trajectory.xy_um)[:-1] / np.diff(trajectory.t_s)[:-1]
    assert np.abs(speed / 1000.0 - 1.0).max() < 0.005


def test_spiral_radius_grows_by_one_pitch_per_turn(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(
        ScanPlan(pattern=Pattern.SPIRAL, diameter_um=1100, centre_x_um=200, centre_y_um=-100), config
    )
    offset = trajectory.xy_um - [200.0, -100.0]
    radius = np.hypot(offset[:, 0], offset[:, 1])
    angle = np.unwrap(np.arctan2(offset[:, 1], offset[:, 0]))
    assert angle[-1] > angle[0]  # +x towards +y: clockwise on screen with y down
    one_turn_later = np.interp(angle[1:] + 2 * math.pi, angle[1:], radius[1:])
    inner = angle[1:] + 2 * math.pi <= angle[-1]
    np.testing.assert_allclose((one_turn_later - radius[1:])[inner], 160.0, atol=0.05)
    assert radius[0] == 0.0 and radius[-1] == pytest.approx(550.0)


def test_spiral_arc_length_formula_matches_the_integrated_curve() -> None:
    theta = np.linspace(0.0, 30.0, 300_001)
    b = 160.0 / (2 * math.pi)
    xy = np.stack([b * theta * np.cos(theta), b * theta * np.sin(theta)], axis=1)
    assert spiral_arc_length_um(30.0, 160.0) == pytest.approx(_spacing(xy).sum(), rel=1e-8)


def test_a_1_1_mm_spiral_at_1_mm_s_takes_about_6_s(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(ScanPlan(pattern=Pattern.SPIRAL, diameter_um=1100, speed_um_s=1000), config)
    # Length of r = b theta out to R is close to pi R^2 / pitch.
    assert trajectory.duration_s == pytest.approx(math.pi * 550**2 / 160 / 1000, rel=0.02)
    assert 5.5 < trajectory.duration_s < 6.5


# --- raster -----------------------------------------------------------------------------------------------------


def test_raster_has_constant_speed_and_no_sharp_turns(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(ScanPlan(pattern=Pattern.RASTER, width_um=1000, height_um=800), config)
    spacing = _spacing(trajectory.xy_um)[:-1]
    assert np.abs(spacing - 1.0).max() < 1e-3
    curvature = _turning_curvature_per_um(trajectory.xy_um)
    assert curvature.max() <= 2 / 160 * 1.01
    assert curvature.max() >= 2 / 160 * 0.99  # the turns really are semicircles of diameter pitch


def test_raster_lines_are_a_pitch_apart_and_fit_the_rectangle(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(
        ScanPlan(pattern=Pattern.RASTER, width_um=1000, height_um=800, centre_x_um=-300), config
    )
    xy = trajectory.xy_um
    assert xy[:, 0].min() == pytest.approx(-800, abs=1e-3) and xy[:, 0].max() == pytest.approx(200, abs=1e-3)
    # 800 um holds five pitches of 160 um: six lines from y = -400 to +400, the first running left to right.
    straight = np.abs(np.diff(xy[:, 1])) < 1e-9
    line_ys = np.unique(np.round(xy[1:][straight, 1], 6))
    np.testing.assert_allclose(line_ys, np.arange(-400.0, 401.0, 160.0))
    np.testing.assert_allclose(xy[0], [-300 - 500 + 80, -400.0])
    np.testing.assert_allclose(xy[-1], [-300 - 500 + 80, 400.0], atol=1e-6)  # even number of lines: back on the left


def test_raster_narrower_than_its_turns_is_refused(config: InstrumentConfig) -> None:
    with pytest.raises(PlanError, match="width_um: 100 um .* must exceed the pitch"):
        build_trajectory(ScanPlan(pattern=Pattern.RASTER, width_um=100, height_um=500), config)


def test_plans_needing_absurdly_many_points_are_refused(config: InstrumentConfig) -> None:
    plan = ScanPlan(pattern=Pattern.RASTER, width_um=3700, height_um=3700, speed_um_s=1)
    with pytest.raises(PlanError, match=f"speed_um_s: .* more than {MAX_POINTS}"):
        build_trajectory(plan, config)


# --- trajectory queries -----------------------------------------------------------------------------------------


def test_position_at_interpolates_and_holds_the_ends(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(
        ScanPlan(pattern=Pattern.LINEAR, length_um=100, speed_um_s=100, point_rate_hz=10), config
    )
    np.testing.assert_allclose(trajectory.position_at(0.55), [5.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(trajectory.position_at([-1.0, 0.25, 5.0]), [[-50, 0], [-25, 0], [50, 0]], atol=1e-9)
    assert trajectory.nearest_index(0.26) == 3 and trajectory.nearest_index(0.24) == 2
    assert trajectory.nearest_index(-3.0) == 0 and trajectory.nearest_index(99.0) == len(trajectory.t_s) - 1
    np.testing.assert_array_equal(trajectory.nearest_index(np.array([0.04, 0.06])), [0, 1])
    with pytest.raises(ValueError):
        trajectory.xy_um[0, 0] = 1.0


# --- workspace --------------------------------------------------------------------------------------------------


def test_leaving_the_workspace_is_refused_naming_the_point_and_limit(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(ScanPlan(pattern=Pattern.LINEAR, length_um=4000), config)
    with pytest.raises(WorkspaceViolation) as raised:
        check_workspace(trajectory, config.workspace)
    assert str(raised.value) == (
        "point 0 (t=0.000 s, x=-2000.0 um, y=0.0 um) leaves the linear workspace: |x| <= 1850 um"
    )


def test_the_first_offending_point_is_named(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(ScanPlan(pattern=Pattern.SPIRAL, diameter_um=1000, centre_y_um=1500), config)
    with pytest.raises(WorkspaceViolation) as raised:
        check_workspace(trajectory, config.workspace)
    index = int(np.argmax(trajectory.xy_um[:, 1] > 1850.0))
    x, y = trajectory.xy_um[index]
    assert index > 0 and np.all(np.abs(trajectory.xy_um[:index]) <= 1850.0)
    assert str(raised.value) == (
        f"point {index} (t={trajectory.t_s[index]:.3f} s, x={x:.1f} um, y={y:.1f} um) "
        f"leaves the linear workspace: |y| <= 1850 um"
    )


def test_the_full_linear_workspace_raster_passes(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(ScanPlan(pattern=Pattern.RASTER, width_um=3700, height_um=3700), config)
    check_workspace(trajectory, config.workspace)
    assert np.abs(trajectory.xy_um[:, 0]).max() == pytest.approx(1850.0)


# --- figures ----------------------------------------------------------------------------------------------------


def test_disc_overlap_fraction() -> None:
    assert disc_overlap_fraction(0.0, 240.0) == 1.0
    assert disc_overlap_fraction(240.0, 240.0) == 0.0
    lens = 2 * (math.pi / 3 - math.sqrt(3) / 4) / math.pi  # two unit discs one radius apart
    assert disc_overlap_fraction(120.0, 240.0) == pytest.approx(lens)


def test_swept_area_of_a_line_is_a_stadium() -> None:
    xy = np.stack([np.linspace(-500, 500, 1001), np.full(1001, 3.3)], axis=1)
    rotated = xy @ np.array([[math.cos(0.4), math.sin(0.4)], [-math.sin(0.4), math.cos(0.4)]])
    stadium_mm2 = (1000 * 240 + math.pi * 120**2) * 1e-6
    assert swept_area_mm2(xy, 240.0) == pytest.approx(stadium_mm2, rel=0.002)
    assert swept_area_mm2(rotated, 240.0) == pytest.approx(stadium_mm2, rel=0.015)


def test_spiral_figures(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(ScanPlan(pattern=Pattern.SPIRAL, diameter_um=1100, speed_um_s=1000), config)
    figures = plan_figures(trajectory, config.active_probe)
    data = figures.to_dict()
    assert data["points"] == len(trajectory.t_s)
    assert data["duration_s"] == pytest.approx(trajectory.duration_s)
    assert data["length_um"] == pytest.approx(1000 * trajectory.duration_s, rel=1e-3)
    assert data["pitch_um"] == pytest.approx(160.0) and data["fov_um"] == 240.0
    assert data["overlap"]["turn_to_turn"] == pytest.approx(1 / 3)
    assert data["overlap"]["frame_to_frame"] == pytest.approx(disc_overlap_fraction(1000 / 120, 240))
    # The spiral ends where its last turn reaches r = 550 um, so the swept disc lies between pi (R - pitch + FoV/2)^2
    # and pi (R + FoV/2)^2 = 1.41 mm^2; the grid count agrees with an independent nearest-neighbour count.
    assert math.pi * 510**2 * 1e-6 < data["area_mm2"] < math.pi * 670**2 * 1e-6
    assert data["area_mm2"] == pytest.approx(_covered_area_mm2(trajectory.xy_um, 240.0), rel=0.01)


def test_linear_figures_have_no_turn_overlap(config: InstrumentConfig) -> None:
    trajectory = build_trajectory(ScanPlan(pattern=Pattern.LINEAR, length_um=1000, speed_um_s=2400), config)
    data = plan_figures(trajectory, config.probes["dual_wavelength"]).to_dict()
    assert data["overlap"]["turn_to_turn"] is None and data["pitch_um"] is None
    assert data["overlap"]["frame_to_frame"] == pytest.approx(disc_overlap_fraction(40.0, 240.0))
