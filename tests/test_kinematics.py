"""The instrument's kinematic model: scales, round trips, the cam's non-linearities and the tip's axial deviation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from endoscan.configuration import load_config
from engine.config import InstrumentConfig, second_moment_of_area_mm4
from engine.kinematics import BEARING_RADIUS_UM, Kinematics, UnreachableError

EDGE_V = 1850.0 / 664.0


@pytest.fixture(scope="module")
def config() -> InstrumentConfig:
    return load_config()


@pytest.fixture(scope="module")
def kinematics(config: InstrumentConfig) -> Kinematics:
    return Kinematics(config)


def _grid(half_width: float, n: int) -> np.ndarray:
    axis = np.linspace(-half_width, half_width, n)
    return np.stack(np.meshgrid(axis, axis), axis=-1)


def _numerical_jacobian(kinematics: Kinematics, volts: np.ndarray, dv: float = 1e-5) -> np.ndarray:
    columns = [
        (kinematics.volts_to_tip_um(volts + step) - kinematics.volts_to_tip_um(volts - step)) / (2 * dv)
        for step in (np.array([dv, 0.0]), np.array([0.0, dv]))
    ]
    return np.stack(columns, axis=-1)


def test_motor_angle_is_the_papers_r_times_volts(kinematics: Kinematics) -> None:
    np.testing.assert_allclose(kinematics.volts_to_motor_deg([1.0, -2.0]), [2.34375, -4.6875], rtol=1e-12)
    np.testing.assert_allclose(kinematics.motor_deg_to_volts([[2.34375, 23.4375]]), [[1.0, 10.0]], rtol=1e-12)


def test_zero_volts_puts_the_tip_at_the_workspace_centre(kinematics: Kinematics) -> None:
    np.testing.assert_allclose(kinematics.volts_to_tip_um([0.0, 0.0]), [0.0, 0.0], atol=1e-9)


def test_slope_at_the_centre_is_664_um_per_v_on_both_axes(kinematics: Kinematics) -> None:
    jacobian = _numerical_jacobian(kinematics, np.zeros(2))
    np.testing.assert_allclose(np.diag(jacobian), [664.0, 664.0], atol=1e-3)
    assert abs(jacobian[0, 1]) < 1e-3 and abs(jacobian[1, 0]) < 1e-3
    np.testing.assert_allclose(kinematics.tip_um_per_v_at_centre, (664.0, 664.0), atol=1e-4)


def test_beam_follows_the_papers_formulas(kinematics: Kinematics, config: InstrumentConfig) -> None:
    tube = config.tube
    e_i = tube.elastic_modulus_gpa * 1e3 * second_moment_of_area_mm4(tube)
    a, s_l = tube.cam_distance_mm, tube.length_mm
    r_p_mm = 0.5
    load_n = 6 * e_i * r_p_mm / (2 * a**3)
    delta_um = load_n * a**2 * (3 * s_l - a) / (6 * e_i) * 1e3
    assert delta_um == pytest.approx(2.4 * r_p_mm * 1e3, rel=1e-12)
    cam = kinematics.centre_cam_um
    moved = kinematics.cam_um_to_tip_um(cam + [0.0, 10.0]) - kinematics.cam_um_to_tip_um(cam)
    np.testing.assert_allclose(moved, [0.0, 24.0], atol=1e-9)


def test_round_trips_are_far_below_a_micrometre_across_the_linear_workspace(kinematics: Kinematics) -> None:
    tip = _grid(1850.0, 41)
    assert np.abs(kinematics.volts_to_tip_um(kinematics.tip_um_to_volts(tip)) - tip).max() < 1e-6
    volts = _grid(EDGE_V, 41)
    assert np.abs(kinematics.tip_um_to_volts(kinematics.volts_to_tip_um(volts)) - volts).max() < 1e-9
    cam = kinematics.tip_um_to_cam_um(tip)
    assert np.abs(kinematics.motor_deg_to_cam_um(kinematics.cam_um_to_motor_deg(cam)) - cam).max() < 1e-6


def test_round_trip_holds_in_the_non_linear_margin_too(kinematics: Kinematics) -> None:
    tip = _grid(1995.0, 21)
    assert np.abs(kinematics.volts_to_tip_um(kinematics.tip_um_to_volts(tip)) - tip).max() < 1e-6


def test_linear_workspace_departs_from_664_um_per_v_by_the_lever_arc_and_crown(
    kinematics: Kinematics, config: InstrumentConfig
) -> None:
    volts = _grid(EDGE_V, 41)
    deviation = kinematics.volts_to_tip_um(volts) - 664.0 * volts
    assert 1.0 < np.abs(deviation).max() < 6.0
    # At the right edge, lever 1's bearing moves L sin(theta), not L theta, and drifts L (1 - cos(theta)) along its
    # crowned flank; lever 2's bearing slides along its own flank by L sin(theta). Sliding off a crown's apex by s
    # lets the cam follow the bearing by s^2 / (2 (rho + r_b)).
    lever_um = config.actuator.lever_length_mm * 1e3
    theta = math.radians(EDGE_V * config.actuator.deg_per_v)
    contact_radius_um = config.actuator.cam_crown_radius_mm * 1e3 + BEARING_RADIUS_UM
    edge = kinematics.volts_to_tip_um([EDGE_V, 0.0]) - [664.0 * EDGE_V, 0.0]
    arc_um = lever_um * (theta - math.sin(theta))
    own_crown_um = (lever_um * (1 - math.cos(theta))) ** 2 / (2 * contact_radius_um)
    assert edge[0] == pytest.approx(-2.4 * (arc_um - own_crown_um), rel=1e-3)
    assert edge[1] == pytest.approx(-2.4 * (lever_um * math.sin(theta)) ** 2 / (2 * contact_radius_um), rel=1e-2)


def test_analytic_jacobian_matches_finite_differences(kinematics: Kinematics) -> None:
    volts = np.array([[1.0, 2.0], [-2.5, 2.7], [3.0, -2.9], [-3.05, 3.15]])
    np.testing.assert_allclose(
        kinematics.jacobian_um_per_v(volts), np.stack([_numerical_jacobian(kinematics, v) for v in volts]), atol=1e-3
    )


def test_right_and_upper_edges_flatten_as_the_levers_lift_off(kinematics: Kinematics) -> None:
    right = kinematics.volts_to_tip_um([[3.0, 0.0], [3.5, 0.0], [6.0, 0.0]])
    assert right[0, 0] < right[1, 0] == right[2, 0] == pytest.approx(2000.0, abs=1e-9)
    slopes = kinematics.jacobian_um_per_v([[2.9, 0.0], [3.0, 0.0], [3.1, 0.0], [3.5, 0.0]])[:, 0, 0]
    assert 664.0 > slopes[0] > slopes[1] > slopes[2] > slopes[3] == 0.0
    assert slopes[1] < 0.75 * 664.0
    upper = kinematics.volts_to_tip_um([[0.0, -3.5], [0.0, -6.0]])
    np.testing.assert_allclose(upper[:, 1], [-2000.0, -2000.0], atol=1e-9)
    contact = kinematics.in_contact(kinematics.volts_to_motor_deg([[6.0, 0.0], [0.0, -6.0], [2.0, -2.0]]))
    assert contact.tolist() == [[False, True], [True, False], [True, True]]


def test_left_and_lower_edges_hit_the_mechanical_stop(kinematics: Kinematics) -> None:
    stopped = kinematics.volts_to_tip_um([[-3.5, 0.0], [-6.0, 0.0], [0.0, 3.5], [0.0, 6.0]])
    np.testing.assert_allclose(stopped[:2, 0], [-2000.0, -2000.0], atol=1e-9)
    np.testing.assert_allclose(stopped[2:, 1], [2000.0, 2000.0], atol=1e-9)
    # Pressing into the stop, the levers stay on the cam.
    assert kinematics.in_contact(kinematics.volts_to_motor_deg([[-6.0, 6.0]])).all()


def test_response_is_smooth_through_the_edge_blends(kinematics: Kinematics) -> None:
    v1 = np.arange(2.6, 3.4, 0.001)
    slopes = kinematics.jacobian_um_per_v(np.stack([v1, np.zeros_like(v1)], axis=-1))[:, 0, 0]
    assert slopes.max() > 600.0 and slopes.min() == 0.0
    # A kink would jump by ~664 um/V between neighbours; the C1 blend changes by a few um/V per mV.
    assert np.abs(np.diff(slopes)).max() < 5.0


def test_reachable_workspace_is_the_4_mm_square(kinematics: Kinematics) -> None:
    step = 20.0
    tip = _grid(2500.0, int(5000 / step) + 1)
    reachable = kinematics.reachable(tip)
    area_mm2 = reachable.sum() * step**2 * 1e-6
    assert area_mm2 == pytest.approx(4.0**2, rel=0.02)
    assert reachable[np.all(np.abs(tip) <= 1850.0, axis=-1)].all()


@pytest.mark.parametrize(
    ("target", "limit"),
    [
        ((2100.0, 0.0), "lever 1 lifts off the cam: x <= 2000 um"),
        ((0.0, -2100.0), "lever 2 lifts off the cam: y >= -2000 um"),
        ((-2100.0, 0.0), "mechanical stop: x >= -2000 um"),
        ((0.0, 2100.0), "mechanical stop: y <= 2000 um"),
    ],
)
def test_unreachable_targets_are_refused_naming_the_point_and_edge(kinematics: Kinematics, target, limit) -> None:
    with pytest.raises(UnreachableError) as raised:
        kinematics.tip_um_to_volts([(0.0, 0.0), (100.0, 100.0), target])
    assert f"point 2 (x={target[0]:.1f} um, y={target[1]:.1f} um)" in str(raised.value)
    assert limit in str(raised.value)


def test_targets_needing_more_than_the_output_limit_are_refused(config: InstrumentConfig) -> None:
    limited = config.model_copy(update={"actuator": config.actuator.model_copy(update={"v_limit_v": 2.0})})
    kinematics = Kinematics(limited)
    assert not kinematics.reachable([1850.0, 0.0]) and kinematics.reachable([1000.0, 0.0])
    with pytest.raises(UnreachableError, match=r"needs v1 = 2\.79\d V, beyond the output limit \+-2 V"):
        kinematics.tip_um_to_volts([1850.0, 0.0])


def test_bad_input_is_refused_naming_it(kinematics: Kinematics) -> None:
    with pytest.raises(ValueError, match=r"volts must be an array of shape \(\.\.\., 2\)"):
        kinematics.volts_to_tip_um([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match=r"volts point 1: v2 = 12\.000 V is outside the analog input range"):
        kinematics.volts_to_tip_um([[0.0, 0.0], [0.0, 12.0]])
    with pytest.raises(UnreachableError, match="outside the cam's travel"):
        kinematics.cam_um_to_motor_deg([10.0, 0.0])


def test_axial_shortening_is_the_elastic_curve_integral(kinematics: Kinematics, config: InstrumentConfig) -> None:
    tip = np.array([-1850.0, 1850.0])
    r_p_mm = float(np.linalg.norm(kinematics.tip_um_to_cam_um(tip))) * 1e-3
    a, s_l = config.tube.cam_distance_mm, config.tube.length_mm
    x = np.linspace(0.0, s_l, 200_001)
    load_over_ei = 3.0 * r_p_mm / a**3  # P = 3 E I r_p / a^3 puts the cam point at r_p
    w = np.where(x <= a, load_over_ei * x**2 * (3 * a - x) / 6, load_over_ei * a**2 * (3 * x - a) / 6)
    slope = np.gradient(w, x)
    shortening_um = 0.5 * np.trapezoid(slope**2, x) * 1e3
    assert kinematics.tip_axial_shortening_um(tip) == pytest.approx(shortening_um, rel=1e-4)


def test_axial_deviation_from_the_fitted_plane_stays_below_50_um(kinematics: Kinematics) -> None:
    corners = np.array([[1850.0, 1850.0], [-1850.0, 1850.0], [1850.0, -1850.0], [-1850.0, -1850.0]])
    deviation = kinematics.tip_axial_deviation_um(corners)
    assert np.all((deviation > 40.0) & (deviation < 50.0))
    assert kinematics.tip_axial_deviation_um([0.0, 0.0]) < -15.0
    # The plane is the least-squares fit: residuals over the workspace average to zero and carry no tilt.
    midpoints = (np.arange(100) + 0.5) / 100 * 3700.0 - 1850.0
    tip = np.stack(np.meshgrid(midpoints, midpoints), axis=-1).reshape(-1, 2)
    residual = kinematics.tip_axial_deviation_um(tip)
    assert abs(residual.mean()) < 0.01
    assert abs(np.mean(residual * tip[:, 0])) < 0.01 * 1850.0 and abs(np.mean(residual * tip[:, 1])) < 0.01 * 1850.0
