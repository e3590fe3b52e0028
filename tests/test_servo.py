"""Visual servo: the image-to-drive mapping, the controller's guards, and its tuning on a closed-loop plant model.

The plant (below) is the instrument as the servo sees it: the planned setpoint plus the correction goes to two
position-controlled axes (second order, the simulator's 40 Hz and damping 0.9); the tissue under the tip is dragged
along by 0.145 of the tip's excursion through a 0.3 s lag (the simulator's TissueDrag) and may sit on a stage moving
at random within +-100 um at 1.25 mm/s (the simulator's StageMotion); every 1/120 s a frame measures the tip relative
to the tissue with 0.2 um noise, and the measurement reaches the servo 8 ms after the exposure. The measurement may be
mapped into the drive frame with a phi off by phi_error_deg: the phi calibration's error, which the servo cannot see.
The plan is the paper's 1.1 mm Archimedean spiral at 1 mm/s, pitch 160 um. Everything is seeded, so the figures are
exact.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
import scipy.linalg
from pydantic import ValidationError

from drivers.sim.config import TissueSimConfig
from drivers.sim.tissue_motion import StageMotion, TissueDrag
from engine.clock import VirtualClock
from engine.config import InstrumentConfig
from engine.servo import ImageToDrive, ServoConfig, VisualServo
from engine.trajectory import ScanPlan, Trajectory, build_trajectory

FRAME_PERIOD_S = 1.0 / 120.0
TICK_S = 0.001


# --- the plant ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlantRun:
    """One run sampled at the control ticks, drive frame, um."""

    t_s: np.ndarray
    planned_um: np.ndarray
    relative_um: np.ndarray
    correction_um: np.ndarray

    @property
    def error_um(self) -> np.ndarray:
        return self.planned_um - self.relative_um

    def rms_error_um(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.error_um**2, axis=1))))

    def diameter_ratio(self) -> float:
        """Size of the path over the tissue (mean of its x and y extents) relative to the plan's."""

        def extent(xy: np.ndarray) -> float:
            return float(np.mean(xy.max(axis=0) - xy.min(axis=0)))

        return extent(self.relative_um) / extent(self.planned_um)


def _axes_step(bandwidth_hz: float, damping: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact one-tick update of a second-order position loop, state (position, velocity), command held."""
    omega = 2.0 * math.pi * bandwidth_hz
    continuous = np.array([[0.0, 1.0, 0.0], [-(omega**2), -2.0 * damping * omega, omega**2], [0.0, 0.0, 0.0]])
    discrete = scipy.linalg.expm(continuous * TICK_S)
    return discrete[:2, :2], discrete[:2, 2]


class Plant:
    """The instrument, tissue and camera as the servo sees them. Runs follow one another; the state carries on.

    axes_bandwidth_hz None makes the tip follow the setpoint exactly. workspace_half_width_um clamps every setpoint
    to that box, as the engine does, and reports the clamp to the servo.
    """

    def __init__(
        self,
        *,
        drag_gain: float = 0.145,
        stage: bool = False,
        delay_s: float = 0.008,
        noise_um: float = 0.2,
        axes_bandwidth_hz: float | None = 40.0,
        workspace_half_width_um: float | None = None,
        phi_error_deg: float = 0.0,
        seed: int = 7,
    ) -> None:
        self.clock = VirtualClock()
        self._rng = np.random.default_rng(seed)
        tissue = TissueSimConfig(
            drag_gain=drag_gain,
            deformation=drag_gain > 0,
            disturbance_speed_um_s=1250.0 if stage else 0.0,
            disturbance_range_um=100.0 if stage else 0.0,
        )
        self._drag, self._stage = TissueDrag(tissue), StageMotion(tissue, self._rng)
        self._drag.reset_contact(np.zeros(2))
        self._axes = _axes_step(axes_bandwidth_hz, 0.9) if axes_bandwidth_hz is not None else None
        self._delay_s, self._noise_um, self._half_width_um = delay_s, noise_um, workspace_half_width_um
        self._miscalibration = ImageToDrive(1.0, math.radians(phi_error_deg))
        self._tip_um, self._velocity_um_s, self._relative_um = np.zeros(2), np.zeros(2), np.zeros(2)
        self._pending: list[tuple[float, float, np.ndarray, np.ndarray]] = []
        self._frames = 0
        self._ticks = 0

    def run(
        self,
        servo: VisualServo | None,
        duration_s: float,
        trajectory: Trajectory | None = None,
        tissue_offset_um: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> PlantRun:
        """Run duration_s more; servo None is open loop.

        The trajectory (without one the plan holds the origin) and tissue_offset_um(t_s (N,)) -> (N, 2), a tissue
        displacement imposed on top of drag and stage, run on the time since this run started.
        """
        ticks = int(round(duration_s / TICK_S))
        t_s = (self._ticks + np.arange(ticks + 1)) * TICK_S
        since_start_s = t_s - t_s[0]
        planned = trajectory.position_at(since_start_s) if trajectory is not None else np.zeros((ticks + 1, 2))
        offset = tissue_offset_um(since_start_s) if tissue_offset_um is not None else np.zeros((ticks + 1, 2))
        relative = np.empty((ticks + 1, 2))
        corrections = np.zeros((ticks + 1, 2))
        relative[0] = self._relative_um
        for i in range(ticks):
            self._deliver_results(servo, t_s[i])
            if servo is not None:
                corrections[i] = servo.correction_at(t_s[i])
            self._step(servo, planned[i] + corrections[i])
            self._relative_um = self._tip_um - self._drag.displacement_um - self._stage.displacement_um - offset[i + 1]
            relative[i + 1] = self._relative_um
            self._expose(servo, relative[i], relative[i + 1], t_s[0], trajectory)
            self._ticks += 1
        if servo is not None:
            corrections[-1] = servo.correction_at(t_s[-1])
        return PlantRun(t_s=t_s, planned_um=planned, relative_um=relative, correction_um=corrections)

    def _deliver_results(self, servo: VisualServo | None, t_s: float) -> None:
        while self._pending and self._pending[0][0] <= t_s:
            t_result_s, t_meas_s, estimate_um, planned_um = self._pending.pop(0)
            self.clock.advance_to(t_result_s)
            servo.update(t_meas_s, estimate_um, planned_um, True)
        self.clock.advance_to(t_s)

    def _step(self, servo: VisualServo | None, command_um: np.ndarray) -> None:
        if self._half_width_um is not None:
            requested_um = command_um
            command_um = np.clip(requested_um, -self._half_width_um, self._half_width_um)
            if servo is not None and (requested_um != command_um).any():
                servo.notify_clamped(requested_um - command_um)
        if self._axes is None:
            self._tip_um = command_um
        else:
            a, b = self._axes
            self._tip_um, self._velocity_um_s = (
                a[0, 0] * self._tip_um + a[0, 1] * self._velocity_um_s + b[0] * command_um,
                a[1, 0] * self._tip_um + a[1, 1] * self._velocity_um_s + b[1] * command_um,
            )
        self._drag.step(self._tip_um, TICK_S)
        self._stage.step(TICK_S)

    def _expose(
        self,
        servo: VisualServo | None,
        before_um: np.ndarray,
        after_um: np.ndarray,
        run_start_s: float,
        trajectory: Trajectory | None,
    ) -> None:
        """Frames exposed during this tick see the relative position interpolated to their exposure time."""
        while (t_frame_s := self._frames * FRAME_PERIOD_S) < (self._ticks + 1) * TICK_S:
            f = t_frame_s / TICK_S - self._ticks
            seen_um = self._miscalibration.to_drive(
                (1.0 - f) * before_um + f * after_um + self._rng.normal(0.0, self._noise_um, 2)
            )
            planned_um = (
                trajectory.xy_um[trajectory.nearest_index(t_frame_s - run_start_s)]
                if trajectory is not None
                else np.zeros(2)
            )
            if servo is not None:
                self._pending.append((t_frame_s + self._delay_s, t_frame_s, seen_um, planned_um))
            self._frames += 1


@pytest.fixture(scope="module")
def spiral() -> Trajectory:
    plan = ScanPlan(pattern="spiral", diameter_um=1100.0, speed_um_s=1000.0, pitch_um=160.0)
    return build_trajectory(plan, InstrumentConfig())


def closed_loop(config: ServoConfig | None = None, **plant_options) -> tuple[VisualServo, Plant]:
    plant = Plant(**plant_options)
    return VisualServo(ServoConfig() if config is None else config, plant.clock, FRAME_PERIOD_S), plant


def step_at(t0_s: float, offset_um: tuple[float, float]) -> Callable[[np.ndarray], np.ndarray]:
    """A tissue displacement of offset_um from t0_s on."""

    def offset(t_s: np.ndarray) -> np.ndarray:
        return (t_s >= t0_s)[:, None] * np.array(offset_um)

    return offset


# --- image to drive ----------------------------------------------------------------------------------------------


def test_image_to_drive_follows_the_papers_matrix():
    mapping = ImageToDrive(scale=1.5, phi_rad=math.radians(30.0))
    cos30 = math.cos(math.radians(30.0))
    np.testing.assert_allclose(mapping.to_drive([1.0, 0.0]), [1.5 * cos30, -1.5 * 0.5])
    np.testing.assert_allclose(mapping.to_drive([0.0, 1.0]), [1.5 * 0.5, 1.5 * cos30])
    np.testing.assert_allclose(mapping.to_image([1.5 * cos30, -0.75]), [1.0, 0.0], atol=1e-15)


def test_image_to_drive_round_trips_arrays_of_any_shape():
    points = np.random.default_rng(3).uniform(-2000.0, 2000.0, (4, 6, 2))
    mapping = ImageToDrive(scale=0.97, phi_rad=-2.1)
    assert mapping.to_drive(points).shape == (4, 6, 2)
    np.testing.assert_allclose(mapping.to_image(mapping.to_drive(points)), points, atol=1e-10)
    np.testing.assert_allclose(mapping.to_drive(mapping.to_image(points)), points, atol=1e-10)
    np.testing.assert_allclose(
        np.linalg.norm(mapping.to_drive(points), axis=-1), 0.97 * np.linalg.norm(points, axis=-1)
    )


def test_image_to_drive_refuses_bad_input():
    with pytest.raises(ValueError, match="scale"):
        ImageToDrive(scale=0.0, phi_rad=0.0)
    with pytest.raises(ValueError, match="phi_rad"):
        ImageToDrive(scale=1.0, phi_rad=math.nan)
    with pytest.raises(ValueError, match=r"xy_image_um must have shape \(\.\.\., 2\), got \(3,\)"):
        ImageToDrive(scale=1.0, phi_rad=0.0).to_drive([1.0, 2.0, 3.0])


# --- configuration and input checks ------------------------------------------------------------------------------


def test_servo_config_is_strict_and_bounded():
    with pytest.raises(ValidationError, match="kp\n"):
        ServoConfig(kp=1.0)
    with pytest.raises(ValidationError, match="kp_per_s"):
        ServoConfig(kp_per_s=0.0)
    with pytest.raises(ValidationError, match="ki_per_s2"):
        ServoConfig(ki_per_s2=-1.0)
    with pytest.raises(ValidationError, match="max_correction_um"):
        ServoConfig(max_correction_um=5000.0)


def test_update_refuses_bad_measurements():
    servo, plant = closed_loop()
    with pytest.raises(ValueError, match="frame_period_s"):
        VisualServo(ServoConfig(), plant.clock, 0.0)
    plant.clock.advance_to(0.1)
    servo.update(0.05, [0.0, 0.0], [1.0, 0.0], True)
    with pytest.raises(ValueError, match="t_meas_s must increase"):
        servo.update(0.05, [0.0, 0.0], [1.0, 0.0], True)
    with pytest.raises(ValueError, match="in the future"):
        servo.update(0.2, [0.0, 0.0], [1.0, 0.0], True)
    with pytest.raises(ValueError, match="estimate_drive_um must be finite"):
        servo.update(0.06, [math.nan, 0.0], [1.0, 0.0], True)
    with pytest.raises(ValueError, match=r"planned_drive_um must be \(x, y\)"):
        servo.update(0.07, [0.0, 0.0], [1.0, 0.0, 0.0], True)
    servo.update(0.08, [math.nan, math.nan], [1.0, 0.0], False)
    assert servo.status.rejected == 1 and servo.status.updates == 1


# --- guards ------------------------------------------------------------------------------------------------------


def test_open_loop_gives_zero_and_integrates_nothing(spiral):
    plant = Plant(stage=True)
    servo = VisualServo(ServoConfig(), plant.clock, FRAME_PERIOD_S, enabled=False)
    run = plant.run(servo, spiral.duration_s, spiral)
    assert not run.correction_um.any()
    assert servo.status.integral_um_s == (0.0, 0.0) and servo.status.updates == 0
    unservoed = Plant(stage=True).run(None, spiral.duration_s, spiral)
    np.testing.assert_array_equal(run.relative_um, unservoed.relative_um)


def test_rejected_frames_hold_the_correction():
    servo, plant = closed_loop()
    for k in range(6):
        plant.clock.advance_to(k * FRAME_PERIOD_S + 0.008)
        servo.update(k * FRAME_PERIOD_S, [0.0, 0.0], [20.0, -10.0], True)
    held, integral = servo.status.correction_um, servo.status.integral_um_s
    assert held[0] > 10.0 and held[1] < -5.0
    for k in range(6, 12):
        plant.clock.advance_to(k * FRAME_PERIOD_S + 0.008)
        servo.update(k * FRAME_PERIOD_S, [900.0, 900.0], [20.0, -10.0], False)
        assert servo.correction_at(plant.clock.now_s() + 0.001).tolist() == pytest.approx(list(held))
    assert servo.status.correction_um == held and servo.status.integral_um_s == integral
    assert servo.status.rejected == 6 and servo.status.updates == 6


def test_rate_limit_bounds_the_correction_on_every_tick():
    servo, plant = closed_loop(ServoConfig(max_correction_rate_um_s=2000.0, max_correction_um=1500.0), drag_gain=0.0)
    run = plant.run(servo, 1.0, tissue_offset_um=step_at(0.1, (600.0, 800.0)))
    speed_um_s = np.linalg.norm(np.diff(run.correction_um, axis=0), axis=1) / TICK_S
    assert 1990.0 < speed_um_s.max() <= 2000.0 * (1 + 1e-9)
    # 1000 um at 2 mm/s takes half a second; the correction then settles on the step without overshoot.
    reached_s = run.t_s[np.argmax(np.linalg.norm(run.correction_um, axis=1) > 990.0)]
    assert 0.6 < reached_s < 0.65
    np.testing.assert_allclose(run.correction_um[-1], [600.0, 800.0], atol=0.5)
    assert run.correction_um[:, 0].max() < 602.0


def test_new_corrections_ramp_in_over_half_a_frame():
    config = ServoConfig()
    servo, plant = closed_loop(config)
    plant.clock.advance_to(0.010)
    target = servo.update(0.002, [0.0, 0.0], [4.0, 0.0], True)
    half_frame_s = FRAME_PERIOD_S / 2
    assert servo.correction_at(0.010).tolist() == [0.0, 0.0]
    np.testing.assert_allclose(servo.correction_at(0.010 + half_frame_s / 2), target / 2)
    np.testing.assert_allclose(servo.correction_at(0.010 + half_frame_s), target)
    closed_fraction = -math.expm1(-config.kp_per_s * FRAME_PERIOD_S)
    assert target[0] == pytest.approx(4.0 * closed_fraction + config.ki_per_s2 * 4.0 * FRAME_PERIOD_S**2)


def test_integral_does_not_wind_up_while_saturated():
    # A 500 um push against a 300 um limit for one second, then released.
    servo, plant = closed_loop(ServoConfig(max_correction_um=300.0), drag_gain=0.0)
    pushed = plant.run(servo, 1.1, tissue_offset_um=step_at(0.1, (500.0, 0.0)))
    assert pushed.correction_um[-1, 0] == 300.0 and servo.status.saturated == (True, False)
    assert abs(servo.status.integral_um_s[0]) < 0.01
    released = plant.run(servo, 1.0)
    correction_um = released.correction_um[:, 0]
    assert correction_um.min() > -0.01 * 300.0
    # The way back is the rate limit's (300 um at 3 mm/s): 0.1 s, plus the measurement and actuation delays.
    settled_s = released.t_s[np.argmax(np.abs(correction_um) < 3.0)] - released.t_s[0]
    assert settled_s < 0.15
    assert np.abs(released.error_um[released.t_s - released.t_s[0] > 0.3]).max() < 2.0


def test_workspace_clamp_stops_the_correction_in_that_direction():
    servo, plant = closed_loop(drag_gain=0.0, workspace_half_width_um=50.0)
    run = plant.run(servo, 1.0, tissue_offset_um=step_at(0.1, (200.0, -30.0)))
    # Within one rate-limited frame step (3 mm/s over 1/120 s) of the edge, never the 150 um still asked for.
    pinned = run.t_s > 0.3
    assert run.correction_um[pinned, 0].min() > 49.0 and run.correction_um[:, 0].max() < 50.0 + 25.0
    assert servo.status.clamped_frames > 50 and abs(servo.status.integral_um_s[0]) < 0.01
    np.testing.assert_allclose(run.relative_um[pinned, 0], 50.0 - 200.0, atol=1.0)
    assert run.correction_um[-1, 1] == pytest.approx(-30.0, abs=0.5)
    released = plant.run(servo, 0.5)
    assert released.correction_um[:, 0].min() > -8.0
    np.testing.assert_allclose(released.correction_um[-1], [0.0, 0.0], atol=0.5)


def test_opening_the_loop_ramps_out_the_correction_and_reset_clears_it():
    servo, plant = closed_loop(ServoConfig(max_correction_rate_um_s=1000.0), drag_gain=0.0)
    plant.run(servo, 1.0, tissue_offset_um=step_at(0.0, (100.0, 30.0)))
    now_s = plant.clock.now_s()
    before_um = servo.correction_at(now_s)
    np.testing.assert_allclose(before_um, [100.0, 30.0], atol=0.5)
    servo.set_enabled(False)
    after_50_ms_um = servo.correction_at(now_s + 0.05)
    assert np.linalg.norm(before_um) - np.linalg.norm(after_50_ms_um) == pytest.approx(50.0)
    assert after_50_ms_um[1] / after_50_ms_um[0] == pytest.approx(before_um[1] / before_um[0])
    opened = plant.run(servo, 0.5, tissue_offset_um=step_at(0.0, (100.0, 30.0)))
    assert not opened.correction_um[150:].any()
    assert servo.status.integral_um_s == (0.0, 0.0) and not servo.status.enabled
    servo.set_enabled(True)
    closed = plant.run(servo, 0.5, tissue_offset_um=step_at(0.0, (100.0, 30.0)))
    # A fresh step for the closed loop: 1-2 % past it, the integral's slow tail still on its way back.
    np.testing.assert_allclose(closed.correction_um[-1], [100.0, 30.0], atol=2.0)
    servo.reset()
    assert servo.correction_at(plant.clock.now_s()).tolist() == [0.0, 0.0]
    assert servo.status.updates == 0 and servo.status.t_meas_s is None and servo.status.enabled


# --- tuning on the plant model -----------------------------------------------------------------------------------


def test_step_of_the_tissue_is_closed_without_overshoot():
    servo, plant = closed_loop()
    run = plant.run(servo, 1.5, tissue_offset_um=step_at(0.2, (100.0, 0.0)))
    assert run.error_um[run.t_s >= 0.2, 0].min() > -3.0
    assert np.abs(run.error_um[run.t_s >= 0.3, 0]).max() < 3.0
    assert np.abs(run.error_um[run.t_s >= 1.0]).max() < 1.0


def test_servo_restores_the_spiral_diameter_on_dragged_tissue(spiral):
    open_loop = Plant().run(None, spiral.duration_s, spiral)
    servo, plant = closed_loop()
    closed = plant.run(servo, spiral.duration_s, spiral)
    assert open_loop.diameter_ratio() == pytest.approx(0.90, abs=0.01)
    assert abs(closed.diameter_ratio() - 1.0) < 0.002
    assert closed.rms_error_um() < 3.0 and open_loop.rms_error_um() > 40.0


def test_servo_suppresses_a_randomly_moving_stage(spiral):
    open_loop = Plant(stage=True).run(None, spiral.duration_s, spiral)
    servo, plant = closed_loop(stage=True)
    closed = plant.run(servo, spiral.duration_s, spiral)
    assert closed.rms_error_um() < 24.0
    assert open_loop.rms_error_um() > 3.0 * closed.rms_error_um()
    assert servo.status.rejected == 0 and servo.status.saturated == (False, False)
    unled, plant = closed_loop(ServoConfig(velocity_lead=0.0), stage=True)
    assert plant.run(unled, spiral.duration_s, spiral).rms_error_um() > 1.2 * closed.rms_error_um()


def test_a_phi_error_turns_the_path_the_servo_follows(spiral):
    # The servo drives the measured path onto the plan, so a measurement turned by phi_error turns the true path by as
    # much about the scan's start: an error of 2 sin(phi_error / 2) times the distance from it, which no gain removes.
    phi_error_deg = 6.5
    servo, plant = closed_loop(phi_error_deg=phi_error_deg)
    turned = plant.run(servo, spiral.duration_s, spiral)
    radius_rms_um = float(np.sqrt(np.mean(np.sum((turned.planned_um - turned.planned_um[0]) ** 2, axis=1))))
    chord = 2.0 * math.sin(math.radians(phi_error_deg) / 2.0)
    assert turned.rms_error_um() == pytest.approx(chord * radius_rms_um, rel=0.05)
    assert abs(turned.diameter_ratio() - 1.0) < 0.01
    # Phi calibrated on the moving stage errs by about 6.5 deg, and the servo then misses the stage target (30 um RMS);
    # calibrated at rest, the mechanical error field leaves about 2 deg, within it.
    servo, plant = closed_loop(phi_error_deg=phi_error_deg, stage=True)
    assert plant.run(servo, spiral.duration_s, spiral).rms_error_um() > 45.0
    servo, plant = closed_loop(phi_error_deg=2.0, stage=True)
    at_rest = plant.run(servo, spiral.duration_s, spiral)
    open_loop = Plant(phi_error_deg=2.0, stage=True).run(None, spiral.duration_s, spiral)
    assert at_rest.rms_error_um() < 28.0 and open_loop.rms_error_um() > 2.9 * at_rest.rms_error_um()


def test_papers_literal_gains_leave_the_drag_uncorrected(spiral):
    servo, plant = closed_loop(ServoConfig(kp_per_s=10 / 60, ki_per_s2=0.4 / 3600))
    assert plant.run(servo, spiral.duration_s, spiral).diameter_ratio() < 0.91


@pytest.mark.parametrize("delay_s", [0.004, 0.020])
def test_processing_delay_costs_lag_not_stability(spiral, delay_s):
    servo, plant = closed_loop(delay_s=delay_s)
    step = plant.run(servo, 1.5, tissue_offset_um=step_at(0.2, (100.0, 0.0)))
    assert step.error_um[step.t_s >= 0.2, 0].min() > -4.0
    assert np.abs(step.error_um[step.t_s >= 1.0]).max() < 1.0
    servo, plant = closed_loop(delay_s=delay_s)
    assert abs(plant.run(servo, spiral.duration_s, spiral).diameter_ratio() - 1.0) < 0.005


def test_ideal_axes_need_only_their_actuation_lag_retuned(spiral):
    config = ServoConfig(actuation_lag_s=0.0)
    servo, plant = closed_loop(config, axes_bandwidth_hz=None)
    step = plant.run(servo, 1.5, tissue_offset_um=step_at(0.2, (100.0, 0.0)))
    assert step.error_um[step.t_s >= 0.2, 0].min() > -3.0
    servo, plant = closed_loop(config, axes_bandwidth_hz=None, stage=True)
    stage = plant.run(servo, spiral.duration_s, spiral)
    open_loop = Plant(axes_bandwidth_hz=None, stage=True).run(None, spiral.duration_s, spiral)
    assert stage.rms_error_um() < 18.0 and open_loop.rms_error_um() > 4.0 * stage.rms_error_um()
