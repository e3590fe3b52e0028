"""The laser procedure through the engine on the simulated instrument: aim on the mosaic, arm, fire, re-scan.

One session (fixed seed, VirtualClock) with the arming timeout shortened to ARM_TIMEOUT_S so expiry is quick to see.
The laser fibre sits 1 mm beside the probe (config laser.offset_x_um), so aiming moves the probe 1 mm away from the
target and the re-scan finds the mark where the first scan's mosaic showed the target.
"""

from __future__ import annotations

import numpy as np
import pytest

from endoscan.procedures import aim_arm_fire, open_session, run_scan
from endoscan.session import InstrumentSession
from engine.events import EventCode
from engine.instrument_state import InstrumentState
from engine.scan_record import ScanRecord
from engine_sessions import (
    assert_refused_naming_state,
    darkest_blob_centre_um,
    mosaic_to_tissue,
    recover,
    run_until_running,
    spiral,
    with_fields,
)
from sim_recordings import sim_config

S = InstrumentState
ARM_TIMEOUT_S = 1.0
SCAN_DIAMETER_UM = 500.0
TARGET_TOLERANCE_UM = 30.0
TARGET_FROM_CENTRE_UM = np.array([80.0, -60.0])


@pytest.fixture(scope="module")
def session() -> InstrumentSession:
    config = with_fields(sim_config(phantom="cells", seed=3), "laser", arm_timeout_s=ARM_TIMEOUT_S)
    session = open_session(config)
    yield session
    session.close()


@pytest.fixture(scope="module")
def ablation(session: InstrumentSession):
    """First scan, a target on its mosaic, aim-arm-fire, re-scan of the same area."""
    first, first_truth = run_scan(session, spiral(SCAN_DIAMETER_UM))
    x0, y0, x1, y1 = first.mosaic.bounds_um()
    target = np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0]) + TARGET_FROM_CENTRE_UM
    aim_arm_fire(session, (float(target[0]), float(target[1])))
    shot = session.sim.truth.laser_shots[-1]
    second, _ = run_scan(session, spiral(SCAN_DIAMETER_UM))
    return first, first_truth, target, shot, second


def _aim(session: InstrumentSession, target_um: np.ndarray) -> None:
    engine = session.engine
    session.require(engine.set_target(float(target_um[0]), float(target_um[1]), source="test"), "set target")
    session.require(engine.move_to_target(source="test"), "move to target")
    session.wait(session.ready, 20.0, "move to target")
    session.wait(lambda: engine.interlock.arm_refusal() is None, 2.0, "settling at the aim point")


def _arm_at_mosaic_centre(session: InstrumentSession) -> None:
    recover(session)
    mosaic = session.engine.scans[-1].mosaic
    x0, y0, x1, y1 = mosaic.bounds_um()
    _aim(session, np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0]))
    session.require(session.engine.arm_laser(source="test"), "arm")
    assert session.engine.state.current is S.laser_armed and session.engine.interlock.armed


def test_ablation_spot_lies_on_the_target_in_the_tissue(session: InstrumentSession, ablation) -> None:
    first, first_truth, target, shot, _ = ablation
    assert session.sim.laser.pulses_delivered == 1
    # Ground truth: the mosaic frame maps onto the tissue through the first scan's first accepted frame, rotated
    # by the optics' true phi (the simulator's phi_deg; the calibrated phi is an estimate of it).
    to_tissue = mosaic_to_tissue(first, first_truth, session.engine.config.simulation.phi_deg)
    error_um = float(np.hypot(*(np.asarray(shot.spot_tissue_um) - to_tissue(target))))
    assert error_um < TARGET_TOLERANCE_UM, error_um


def test_ablation_spot_in_the_rescan_mosaic_lies_on_the_target(session: InstrumentSession, ablation) -> None:
    _, _, target, _, second = ablation
    # The re-scan's mosaic is in the same session frame as the first scan's, so the mark is found near the target.
    spot = darkest_blob_centre_um(second, target, radius_um=150.0, blob_um=session.engine.config.laser.spot_diameter_um)
    error_um = float(np.hypot(*(spot - target)))
    assert error_um < TARGET_TOLERANCE_UM, (spot, target, error_um)


def test_arming_is_refused_while_scanning(session: InstrumentSession, ablation) -> None:
    recover(session)
    record: ScanRecord = run_until_running(session, spiral(400.0))
    decision = session.engine.arm_laser(source="test")
    assert_refused_naming_state(decision, S.scanning)
    assert not session.engine.interlock.armed
    assert session.engine.interlock.arm_refusal() == "a scan is running"
    assert record.status.value == "running" and session.engine.state.current is S.scanning
    session.require(session.engine.abort_scan(source="test"), "abort")


def test_arming_expires_after_the_arm_timeout(session: InstrumentSession, ablation) -> None:
    _arm_at_mosaic_centre(session)
    engine = session.engine
    armed_at_s = engine.clock.now_s()
    engine.advance(ARM_TIMEOUT_S - 0.05)
    assert engine.interlock.armed and engine.state.current is S.laser_armed
    engine.advance(0.1)
    assert not engine.interlock.armed
    assert engine.state.current is S.ready
    expiry = engine.events.events(codes=[EventCode.laser_arm_expired], t_from_s=armed_at_s)
    assert expiry, "no expiry event"
    assert expiry[0].t_s - armed_at_s == pytest.approx(ARM_TIMEOUT_S, abs=0.002)
    assert_refused_naming_state(engine.fire_laser(source="test"), S.ready)
    assert session.sim.laser.pulses_delivered == 1


def test_estop_disarms_the_laser(session: InstrumentSession, ablation) -> None:
    _arm_at_mosaic_centre(session)
    engine = session.engine
    session.require(engine.estop(source="test"), "estop")
    assert engine.state.current is S.estop
    assert not engine.interlock.armed
    assert engine.interlock.latched_by == "estop"
    assert engine.interlock.arm_refusal() == "interlock latched by estop: reset first"
    recover(session)


def test_a_motion_command_cancels_arming(session: InstrumentSession, ablation) -> None:
    _arm_at_mosaic_centre(session)
    engine = session.engine
    session.require(engine.home(source="test"), "home")
    assert engine.state.current is S.homing
    assert not engine.interlock.armed
    assert any(
        e.code is EventCode.laser_disarmed and "left laser_armed" in e.details["reason"]
        for e in engine.events.events()[-10:]
    )
    session.wait(session.ready, 10.0, "homing")
    assert not engine.interlock.armed
