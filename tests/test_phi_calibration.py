"""The phi calibration's legs and its accuracy on simulated mechanisms it was not tuned on.

phi matters most to the laser: the fibre sits 1 mm beside the probe, so every 0.1 deg of phi error moves the spot
1.7 um off the target. The mechanism's repeatable error field (a different one per seed) is what tilts a leg.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from endoscan.procedures import open_session
from endoscan.session import InstrumentSession
from engine.calibration_routines import frames_shortfall, phi_waypoints_um
from engine.events import EventCode
from engine.instrument_state import InstrumentState
from engine_sessions import FailingCamera
from sim_recordings import sim_config

LEG_UM = 1800.0
HALF_WIDTH_UM = 1850.0


def test_the_spokes_cross_at_the_start_when_they_fit_the_workspace() -> None:
    points = phi_waypoints_um(np.array([100.0, -50.0]), LEG_UM, 2, HALF_WIDTH_UM, HALF_WIDTH_UM)
    assert len(points) == 6
    np.testing.assert_allclose(points[0], [1000.0, -50.0])
    np.testing.assert_allclose(points[1], [-800.0, -50.0])
    np.testing.assert_allclose(points[3], [100.0, 850.0], atol=1e-9)
    np.testing.assert_allclose(points[4], [100.0, -950.0], atol=1e-9)
    np.testing.assert_allclose(points[2], [100.0, -50.0])


def test_the_centre_moves_in_so_that_no_spoke_leaves_the_workspace() -> None:
    points = np.array(phi_waypoints_um(np.array([1800.0, -1700.0]), LEG_UM, 3, HALF_WIDTH_UM, HALF_WIDTH_UM))
    assert np.abs(points).max() <= HALF_WIDTH_UM + 1e-9
    np.testing.assert_allclose(points[2], [950.0, -950.0])


def test_a_leg_longer_than_the_workspace_is_refused_naming_the_setting() -> None:
    with pytest.raises(ValueError, match="calibration_scan_um 4000"):
        phi_waypoints_um(np.zeros(2), 4000.0, 2, HALF_WIDTH_UM, HALF_WIDTH_UM)
    with pytest.raises(ValueError, match="calibration_directions"):
        phi_waypoints_um(np.zeros(2), LEG_UM, 0, HALF_WIDTH_UM, HALF_WIDTH_UM)


@pytest.fixture(scope="module")
def seed6() -> Iterator[InstrumentSession]:
    """A mechanism of a seed the calibration was not tuned on, calibrated by the operator's procedure."""
    session = open_session(sim_config(phantom="cells", seed=6))
    yield session
    session.close()


def test_phi_is_within_half_a_degree_on_mechanisms_of_other_seeds(seed6: InstrumentSession) -> None:
    # The paper's repeated 800 um x lines was 1.56 deg off on this mechanism (27 um at the fibre).
    calibration = seed6.engine.calibration
    assert calibration is not None
    error_deg = calibration.phi_deg - seed6.engine.config.simulation.phi_deg
    print(f"seed 6: phi {calibration.phi_deg:.3f} deg, error {error_deg:+.3f} deg")
    assert abs(error_deg) < 0.5
    assert calibration.fit is not None and calibration.fit.residual_um < 30.0


def test_phi_with_the_camera_late_for_two_seconds_repeats_that_leg_and_calibrates(seed6: InstrumentSession) -> None:
    # On a busy machine the frames stopped for over a second in the middle of a leg: the track restarts after such a
    # gap where the prediction puts it, so that leg's displacement is not measured; it is run again.
    engine = seed6.engine
    camera = FailingCamera(engine.devices.camera)
    engine.devices.camera = camera
    try:
        seq = engine.events.last_seq
        seed6.require(engine.calibrate_phi(source="test"), "phi")
        engine.advance(1.0)
        camera.withholding = True
        engine.advance(2.0)
        camera.withholding = False
        assert engine.run_until(lambda: engine.state.current is not InstrumentState.calibrating, 120.0)
        codes = [event.code for event in engine.events.events(since_seq=seq)]
        assert codes.count(EventCode.camera_late) == 1 and codes.count(EventCode.camera_on_time) == 1
        ended = engine.events.events(since_seq=seq, codes=[EventCode.phi_calibrated, EventCode.phi_failed])
        assert [event.code for event in ended] == [EventCode.phi_calibrated], ended
        assert ended[0].details["legs_repeated"] >= 1
        calibration = engine.calibration
        assert calibration is not None and calibration.fit is not None
        error_deg = calibration.phi_deg - engine.config.simulation.phi_deg
        residual_um = calibration.fit.residual_um
        print(f"phi {calibration.phi_deg:.3f} deg, error {error_deg:+.3f} deg, residual {residual_um:.1f} um")
        assert abs(error_deg) < 0.5 and residual_um < 30.0
    finally:
        engine.devices.camera = camera.inner


def test_the_cause_named_for_frames_that_could_not_carry_a_calibration() -> None:
    assert frames_shortfall(115.0, 120.0, 900, 30) is None
    assert frames_shortfall(math.inf, 120.0, 0, 0) is None
    late = frames_shortfall(31.0, 120.0, 900, 600)
    assert late is not None and late.startswith("the camera delivered only 31 of its 120 frames per second")
    rejected = frames_shortfall(118.0, 120.0, 900, 360)
    assert rejected == (
        "40 % of the frames could not be registered: the tissue may lack texture the camera can follow, or it moved"
    )
