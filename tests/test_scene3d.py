"""The viser 3D view on loopback, fed by a real engine on the simulated instrument (VirtualClock).

The engine session loads a phi calibration written here with the simulated probe's true rotation, so it skips the
phi scans and is ready in under a second; everything after that (homing, background, scan, aiming, the pulse) is the
engine's own. The scene's update thread drains the telemetry at 10 Hz in real time while the test advances the
virtual clock in steps and waits for the scene to catch up, so what is checked is the path the console uses.
"""

from __future__ import annotations

import math
import urllib.request
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from endoscan.configuration import EndoscanConfig
from endoscan.procedures import aim_arm_fire, open_session, run_scan
from endoscan.session import InstrumentSession
from engine.events import EventCode
from engine.kinematics import Kinematics
from engine.laser_interlock import InterlockStatus
from engine.probe_calibration import ProbeCalibration, save_probe_calibration
from engine.publish import Subscription
from engine.telemetry import LoopCounters, Telemetry
from engine.trajectory import build_trajectory
from engine_sessions import spiral, with_fields
from server.scene3d import (
    TUBE_CUTAWAY_SEGMENTS,
    TUBE_RINGS,
    TUBE_SIDES,
    VIEW_FOV_RAD,
    BindRefused,
    TipScene,
    check_bind_host,
)
from server.scene3d_style import MIN_FRAME_HALF_MM, bounding_frame, frame_camera, narrowest_fov
from server.settings import is_loopback
from sim_recordings import sim_config
from waiting import wait_until

SCAN_DIAMETER_UM = 600.0
SCAN_SPEED_UM_S = 2000.0
STEP_S = 0.1
CATCH_UP_TIMEOUT_S = 3.0


def telemetry(state: str, scan_id: int | None, measured_um: tuple[float, float]) -> Telemetry:
    """A telemetry sample of a still instrument with no laser target: what a standalone scene is fed."""
    laser = InterlockStatus(
        armed=False,
        remaining_arm_s=0.0,
        arm_timeout_s=20.0,
        arm_refusal="no target",
        target_um=None,
        aim_um=None,
        measured_tip_um=measured_um,
        distance_um=None,
        settle_tolerance_um=5.0,
        settled_for_s=0.0,
        settle_time_s=0.25,
        position_age_s=0.0,
        hardware_enable_ok=True,
        scanning=state == "scanning",
        moving=False,
        latched_by=None,
        pulses_permitted=0,
    )
    return Telemetry(
        t_s=0.0,
        state=state,
        desired=state,
        planned_um=measured_um,
        commanded_um=measured_um,
        measured_um=measured_um,
        estimated_um=None,
        position_um=None,
        position_source=None,
        position_sigma_um=None,
        servo_error_um=(0.0, 0.0),
        servo_correction_um=(0.0, 0.0),
        registration_quality=None,
        registration_accepted=None,
        frame_rate_hz=0.0,
        loop=LoopCounters(ticks_run=0, ticks_missed=0),
        scan_id=scan_id,
        laser=laser,
    )


@pytest.fixture(scope="module")
def config() -> EndoscanConfig:
    return sim_config(phantom="cells", seed=3)


@pytest.fixture(scope="module")
def session(config: EndoscanConfig, tmp_path_factory: pytest.TempPathFactory) -> Iterator[InstrumentSession]:
    directory: Path = tmp_path_factory.mktemp("calibration")
    save_probe_calibration(
        ProbeCalibration(
            probe=config.probe, created_utc=datetime.now(UTC), phi_deg=config.simulation.phi_deg, scale=1.0
        ),
        directory,
    )
    session = open_session(config, calibration_dir=directory)
    yield session
    session.close()


@pytest.fixture(scope="module")
def scene(config: EndoscanConfig, session: InstrumentSession) -> Iterator[TipScene]:
    scene = TipScene(config, host="127.0.0.1", port=0)
    scene.start()
    scene.attach(session.engine)
    yield scene
    scene.stop()


@pytest.fixture(scope="module")
def newest_telemetry(session: InstrumentSession) -> Iterator[Subscription[Telemetry]]:
    """The test's own view of the telemetry, latest value only: what the scene must catch up with."""
    subscription = session.engine.telemetry.subscribe(1)
    yield subscription
    subscription.close()


def _scene_shows(scene: TipScene, measured_um: tuple[float, float]) -> bool:
    """The scene's handles show the tip at measured_um: the label is moved last of the tube, tip and label, so once it
    is there the others are too (the scene's thread updates them after taking the sample)."""
    label_mm = np.asarray(scene.tip_label.position, dtype=float)
    return bool(
        np.allclose(scene.tip_um, measured_um, atol=1e-9)
        and np.allclose(label_mm[:2], np.asarray(measured_um) / 1000.0, atol=1e-6)
    )


def _step(session: InstrumentSession, scene: TipScene, newest: Subscription[Telemetry]) -> Telemetry:
    """Advance the engine STEP_S of virtual time and wait until the scene shows its newest telemetry."""
    session.engine.advance(STEP_S)
    delivery = newest.get_nowait()
    assert delivery is not None, "the engine published no telemetry"
    sample = delivery.item
    wait_until(
        lambda: _scene_shows(scene, sample.measured_um),
        CATCH_UP_TIMEOUT_S,
        f"scene catching up with t = {sample.t_s:.2f} s",
    )
    return sample


def test_non_loopback_hosts_are_refused_without_authentication(config: EndoscanConfig) -> None:
    for host in ("0.0.0.0", "192.168.1.20", "::", "theatre-tablet.local", ""):
        with pytest.raises(BindRefused):
            TipScene(config, host=host, port=0)
    with pytest.raises(BindRefused, match="0.0.0.0"):
        check_bind_host("0.0.0.0", auth_configured=False)
    check_bind_host("0.0.0.0", auth_configured=True)  # the deployment says it is authenticated
    assert all(is_loopback(host) for host in ("127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost"))


def test_the_view_is_served_on_loopback(scene: TipScene) -> None:
    assert scene.url.startswith("http://127.0.0.1:")
    with urllib.request.urlopen(scene.url, timeout=5.0) as response:
        assert response.status == 200
        assert b"<html" in response.read(2000).lower()


def test_linear_workspace_square_has_the_configured_size(config: EndoscanConfig) -> None:
    narrow = with_fields(config, "workspace", half_width_x_um=1700.0, half_width_y_um=1400.0)
    with TipScene(narrow, port=0) as scene:
        for handle, half_x_mm, half_y_mm in ((scene.linear_workspace, 1.7, 1.4), (scene.reachable_workspace, 2.0, 2.0)):
            points = handle.points.reshape(-1, 3)
            assert points[:, 0].min() == pytest.approx(-half_x_mm, abs=1e-6)
            assert points[:, 0].max() == pytest.approx(half_x_mm, abs=1e-6)
            assert points[:, 1].min() == pytest.approx(-half_y_mm, abs=1e-6)
            assert points[:, 1].max() == pytest.approx(half_y_mm, abs=1e-6)
        # Drawn on the surface the tip sweeps: the far corner (-x, +y, away from the unloaded axis) pulls back most.
        kinematics = Kinematics(narrow)
        corner = np.array([-1700.0, 1400.0])
        expected_z_mm = (
            kinematics.tip_axial_shortening_um(np.zeros(2)) - kinematics.tip_axial_shortening_um(corner)
        ) / 1000.0
        points = scene.linear_workspace.points.reshape(-1, 3)
        at_corner = np.argmin(np.hypot(points[:, 0] + 1.7, points[:, 1] - 1.4))
        assert points[at_corner, 2] == pytest.approx(expected_z_mm, abs=1e-6)
        assert expected_z_mm < -0.1


def test_handles_follow_a_live_scan(
    config: EndoscanConfig, session: InstrumentSession, scene: TipScene, newest_telemetry: Subscription[Telemetry]
) -> None:
    for handle in (
        scene.tube,
        scene.tip,
        scene.tip_label,
        scene.linear_workspace,
        scene.reachable_workspace,
        scene.plan,
        scene.trail,
        scene.target,
        scene.marks,
    ):
        assert handle is not None
    engine = session.engine
    plan = spiral(SCAN_DIAMETER_UM, speed_um_s=SCAN_SPEED_UM_S)
    decision, record = engine.start_scan(plan, source="test")
    assert decision.accepted, decision.reason
    assert record is not None

    kinematics = Kinematics(config)
    clamp_z_mm = -(config.tube.length_mm - float(kinematics.tip_axial_shortening_um(np.zeros(2))) / 1000.0)
    tips_mm: list[np.ndarray] = []
    trail_lengths: list[int] = []
    while not record.finished:
        sample = _step(session, scene, newest_telemetry)
        tip_mm = np.array(scene.tip.position)  # a copy: viser updates the array in place
        assert tip_mm[:2] == pytest.approx(np.asarray(sample.measured_um) / 1000.0, abs=1e-6)
        # The tube is bent onto the tip: its last ring is centred on the tip, its first stays at the clamp.
        rings = scene.tube.vertices[: TUBE_RINGS * TUBE_SIDES].reshape(TUBE_RINGS, TUBE_SIDES, 3).mean(axis=1)
        assert rings[-1] == pytest.approx(tip_mm, abs=1e-5)
        assert rings[0][:2] == pytest.approx([2.0, -2.0], abs=1e-6)  # the unloaded axis, (+reach, -reach)
        assert rings[0][2] == pytest.approx(clamp_z_mm, abs=1e-4)  # float32 vertices at 58 mm
        tips_mm.append(tip_mm)
        trail_lengths.append(len(scene.trail_points_mm()))
        assert engine.clock.now_s() < 30.0, "the scan did not finish"

    # The plan is the scan's trajectory (absolute drive frame), a spiral of the planned diameter about its centre.
    planned = scene.plan.points.reshape(-1, 3)
    radius_mm = np.hypot(planned[:, 0] - plan.centre_x_um / 1000.0, planned[:, 1] - plan.centre_y_um / 1000.0)
    assert radius_mm.max() == pytest.approx(SCAN_DIAMETER_UM / 2000.0, rel=0.02)
    assert len(planned) >= min(len(build_trajectory(plan, config).xy_um) - 1, 1000)

    # The tip moved and the trail grew over the scan; the trail's segments join its points without a gap.
    steps_mm = np.linalg.norm(np.diff(np.array(tips_mm)[:, :2], axis=0), axis=1)
    assert np.count_nonzero(steps_mm > 0.01) >= 3, steps_mm
    assert trail_lengths == sorted(trail_lengths) and trail_lengths[-1] > trail_lengths[0] + 20, trail_lengths
    trail = scene.trail_points_mm()
    assert np.hypot(trail[:, 0], trail[:, 1]).max() == pytest.approx(SCAN_DIAMETER_UM / 2000.0, rel=0.15)
    live = scene.trail.points
    assert live.shape[1:] == (2, 3) and np.allclose(live[1:, 0], live[:-1, 1])
    # Measured points lie on the swept surface too.
    expected_z_mm = (
        kinematics.tip_axial_shortening_um(np.zeros(2)) - kinematics.tip_axial_shortening_um(trail[:, :2] * 1000.0)
    ) / 1000.0
    assert trail[:, 2] == pytest.approx(expected_z_mm, abs=1e-6)
    assert scene.telemetry_dropped == 0


def test_laser_target_and_ablation_mark_follow_the_engine(
    config: EndoscanConfig, session: InstrumentSession, scene: TipScene, newest_telemetry: Subscription[Telemetry]
) -> None:
    engine = session.engine
    if engine.scans and engine.scans[-1].finished:
        record = engine.scans[-1]
    else:
        record, _ = run_scan(session, spiral(SCAN_DIAMETER_UM, speed_um_s=SCAN_SPEED_UM_S))
    x0, y0, x1, y1 = record.mosaic.bounds_um()
    assert not scene.target.visible and scene.marks_um == ()
    aim_arm_fire(session, ((x0 + x1) / 2.0 + 50.0, (y0 + y1) / 2.0))
    _step(session, scene, newest_telemetry)

    target_um = engine.interlock.snapshot().target_um
    wait_until(lambda: len(scene.marks_um) == 1, CATCH_UP_TIMEOUT_S, "ablation mark from the event log")
    assert scene.target.visible
    assert np.asarray(scene.target.position)[:2] == pytest.approx(np.asarray(target_um) / 1000.0, abs=1e-6)
    # The pulse hit where the fibre pointed: the probe's commanded position plus the laser's offset, i.e. the target.
    pulse = engine.events.events(codes=[EventCode.laser_pulse])[0]
    probe_um = np.asarray(pulse.details["probe_drive_um"])
    expected_um = probe_um + [config.laser.offset_x_um, config.laser.offset_y_um]
    assert scene.marks_um[0] == pytest.approx(tuple(expected_um), abs=1e-9)
    assert np.hypot(*(expected_um - np.asarray(target_um))) < engine.settings.target_tolerance_um + 1.0
    assert scene.marks.points.shape == (1, 3)
    assert scene.marks.points[0, :2] == pytest.approx(expected_um / 1000.0, abs=1e-6)


def test_standalone_scene_takes_telemetry_plan_target_and_marks(config: EndoscanConfig) -> None:
    with TipScene(config, port=0) as scene:
        scene.set_plan(np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0]]))
        assert scene.plan.points.shape == (2, 2, 3)
        scene.update_from(
            [
                telemetry("ready", None, (10.0, 20.0)),
                telemetry("scanning", 901, (30.0, 40.0)),
                telemetry("scanning", 901, (50.0, 60.0)),
                telemetry("scanning", 901, (math.nan, math.nan)),
            ]
        )
        assert scene.tip_um == (50.0, 60.0)
        assert scene.plan.points.shape == (2, 2, 3)  # not attached: the plan is the caller's, a new scan keeps it
        assert scene.trail_points_mm()[:, :2] == pytest.approx(np.array([[0.03, 0.04], [0.05, 0.06]]))
        assert scene.trail.points.shape == (1, 2, 3)
        # A new scan starts its own trail; telemetry outside a scan moves the tip but adds nothing.
        scene.update_from([telemetry("scanning", 902, (-500.0, 300.0)), telemetry("ready", 902, (-600.0, 300.0))])
        assert scene.trail_points_mm()[:, :2] == pytest.approx(np.array([[-0.5, 0.3]]))
        assert np.asarray(scene.tip.position)[:2] == pytest.approx([-0.6, 0.3])
        assert "x -600 µm" in scene.tip_label.text and "axial deviation" in scene.tip_label.text

        scene.set_target((250.0, -125.0))
        assert scene.target.visible and np.asarray(scene.target.position)[:2] == pytest.approx([0.25, -0.125])
        scene.set_target(None)
        assert not scene.target.visible
        scene.add_ablation_mark((250.0, -125.0))
        scene.add_ablation_mark((300.0, -125.0))
        assert scene.marks.points.shape == (2, 3)
        with pytest.raises(ValueError, match="finite"):
            scene.add_ablation_mark((float("nan"), 0.0))
        with pytest.raises(ValueError, match=r"\(N, 2\)"):
            scene.set_plan(np.zeros((4, 3)))


def test_trail_is_kept_in_chunks_and_only_the_newest_grows(config: EndoscanConfig) -> None:
    with TipScene(config, port=0, trail_chunk_points=100, trail_max_chunks=3) as scene:
        path_um = np.stack([np.linspace(-900.0, 900.0, 250), np.linspace(300.0, -300.0, 250)], axis=1)
        scene.update_from(telemetry("scanning", 7, (float(x), float(y))) for x, y in path_um)
        handles = scene.trail_handles
        # 250 points: two frozen chunks of 100 and a live one; each chunk starts where the previous one ended.
        assert [len(h.points) for h in handles] == [99, 99, 51]
        assert np.allclose(handles[0].points[-1, 1], handles[1].points[0, 0])
        assert scene.trail_points_mm()[:, :2] == pytest.approx(path_um / 1000.0, abs=1e-6)
        frozen = handles[0].points.copy()
        scene.update_from([telemetry("scanning", 7, (950.0, -320.0))])
        assert len(scene.trail.points) == 52 and np.array_equal(handles[0].points, frozen)
        # Past trail_max_chunks the oldest chunk leaves the scene.
        more_um = np.stack([np.linspace(950.0, 1500.0, 150), np.full(150, -320.0)], axis=1)
        scene.update_from(telemetry("scanning", 7, (float(x), float(y))) for x, y in more_um)
        assert len(scene.trail_handles) == 4 and scene.trail_handles[0] is not handles[0]
        kept = scene.trail_points_mm()
        assert kept[-1, :2] == pytest.approx([1.5, -0.32])
        assert len(kept) == 401 - 99  # of 401 points, the first 99 left with chunk 0


def test_browsers_cannot_open_a_public_share_tunnel(config: EndoscanConfig) -> None:
    from viser import _messages as viser_messages

    with TipScene(config, port=0) as scene:
        handlers = scene._server._websock_server._incoming_handlers  # viser has no public view of its handlers
        assert viser_messages.ShareUrlRequest not in handlers
        assert viser_messages.ShareUrlDisconnect in handlers  # the live table: its harmless sibling is still there


def test_framing_fits_the_box_in_the_field_of_view_from_the_clamps_side() -> None:
    centre, half = bounding_frame(np.array([[0.1, -0.2, 0.0], [0.7, 0.2, -0.02], [0.4, 0.0, 0.01]]))
    assert centre == pytest.approx([0.4, 0.0, -0.005]) and half == pytest.approx(0.3)
    pose = frame_camera(centre, half, VIEW_FOV_RAD)
    assert pose.look_at == pytest.approx(tuple(centre))
    offset = np.subtract(pose.position, pose.look_at)
    distance = float(np.linalg.norm(offset))
    assert distance * math.tan(VIEW_FOV_RAD / 2.0) >= max(half, MIN_FRAME_HALF_MM)
    assert offset[2] < 0 and offset[1] > 0  # from the clamp's side (-z) and from +y: +y runs down on screen
    with pytest.raises(ValueError, match="finite"):
        bounding_frame(np.array([[math.nan, 0.0, 0.0]]))
    # A canvas taller than wide (a phone held upright) is fitted by its narrower, horizontal field of view.
    assert narrowest_fov(VIEW_FOV_RAD, 16 / 9) == VIEW_FOV_RAD
    upright = narrowest_fov(VIEW_FOV_RAD, 390 / 844)
    assert math.tan(upright / 2.0) == pytest.approx(math.tan(VIEW_FOV_RAD / 2.0) * 390 / 844)


def test_the_tube_wall_stops_short_of_the_tip_and_its_end_is_outlined(config: EndoscanConfig) -> None:
    with TipScene(config, port=0) as scene:
        scene.update_from([telemetry("ready", None, (-700.0, 350.0))])
        tip_mm = np.asarray(scene.tip.position)
        faces = scene.tube.faces
        ring_of = (faces % (TUBE_RINGS * TUBE_SIDES)) // TUBE_SIDES
        assert ring_of.max() == TUBE_RINGS - 1 - TUBE_CUTAWAY_SEGMENTS  # no face reaches the tip's ring
        rim = scene.tube_outline.points[:TUBE_SIDES, 0]  # the first segments: the outer rim at the tip
        assert rim.mean(axis=0) == pytest.approx(tip_mm, abs=1e-5)
        radii = np.linalg.norm(rim - tip_mm, axis=1)
        assert radii == pytest.approx(config.tube.outer_diameter_mm / 2.0, abs=1e-4)
