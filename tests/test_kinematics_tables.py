"""The control loop's kinematics tables against the exact kinematics they are built from."""

from __future__ import annotations

import numpy as np
import pytest

from endoscan.configuration import load_config, parse_config
from engine.kinematics import Kinematics, UnreachableError
from engine.kinematics_tables import kinematics_tables

UM_PER_V = 664.0


@pytest.fixture(scope="module")
def setup():
    config = load_config()
    inverse, forward = kinematics_tables(config)
    return config, Kinematics(config), inverse, forward


def _workspace_points(config, count: int = 3000) -> np.ndarray:
    rng = np.random.default_rng(7)
    hx, hy = config.workspace.half_width_x_um, config.workspace.half_width_y_um
    points = rng.uniform([-hx, -hy], [hx, hy], (count, 2))
    points[:300, 0] = rng.uniform(hx - 150.0, hx, 300)  # the edge blends, where the maps bend most
    points[300:600, 1] = rng.uniform(-hy, -hy + 150.0, 300)
    return points


def test_inverse_table_matches_the_exact_set_points_to_a_thousandth_of_a_micrometre(setup) -> None:
    config, kinematics, inverse, _ = setup
    points = _workspace_points(config)
    exact_v = kinematics.tip_um_to_volts(points)
    table_v = np.array([inverse.volts(float(x), float(y)) for x, y in points])
    assert np.abs(table_v - exact_v).max() * UM_PER_V < 1e-3


def test_forward_table_matches_the_exact_readback_to_a_twentieth_of_a_micrometre(setup) -> None:
    config, kinematics, _, forward = setup
    angles_deg = kinematics.tip_um_to_motor_deg(_workspace_points(config))
    exact_um = kinematics.motor_deg_to_tip_um(angles_deg)
    table_um = np.array([forward.tip_um(float(a), float(b)) for a, b in angles_deg])
    assert np.abs(table_um - exact_um).max() < 0.05


def test_points_off_the_grid_go_to_the_exact_kinematics(setup) -> None:
    _, kinematics, inverse, forward = setup
    inside_reach_um = (1950.0, -10.0)  # beyond the linear square, within the reachable one
    exact_volts = tuple(kinematics.tip_um_to_volts(np.array(inside_reach_um)))
    assert inverse.volts(*inside_reach_um) == pytest.approx(exact_volts)
    with pytest.raises(UnreachableError, match="reach"):
        inverse.volts(2500.0, 0.0)
    far_deg = (40.0, 0.0)
    assert forward.tip_um(*far_deg) == pytest.approx(tuple(kinematics.motor_deg_to_tip_um(np.array(far_deg))))


def test_tables_are_built_once_per_geometry(setup) -> None:
    config, _, inverse, forward = setup
    again = kinematics_tables(config.model_copy(update={"probe": "dual_wavelength"}))
    assert again[0] is inverse and again[1] is forward
    data = config.model_dump(mode="json")
    data["workspace"]["half_width_x_um"] = 1500.0
    other = kinematics_tables(parse_config(data, source="test"))
    assert other[0] is not inverse
