"""The position filter (engine.position_filter) on synthetic scans whose truth is known exactly: a 1.1 mm spiral at
1 mm/s sampled at 120 fps, kinematics carrying a smooth mechanism error (median about 10 um), tissue still or moving,
and camera positions with the noise they claim, or locked onto the bundle's pattern, or jumping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from engine.position_filter import (
    EstimateSource,
    PositionFilter,
    PositionFilterConfig,
    Transition,
    vision_variance_um2,
)

FPS = 120.0
SPEED_UM_S = 1000.0
PITCH_UM = 160.0


def spiral_um(t_s: np.ndarray) -> np.ndarray:
    """An Archimedean spiral from the centre at constant speed (arc length ~ r^2 * pi / pitch)."""
    r = np.sqrt(SPEED_UM_S * t_s * PITCH_UM / math.pi)
    theta = 2.0 * math.pi * r / PITCH_UM
    return np.stack([r * np.cos(theta), r * np.sin(theta)], axis=-1)


def mechanism_error_um(tip_um: np.ndarray) -> np.ndarray:
    """A smooth repeatable error field (two plane waves, wavelengths 1.5 and 3 mm), median length about 10 um."""
    x, y = tip_um[..., 0], tip_um[..., 1]
    ex = 9.0 * np.cos(2 * math.pi * (x * 0.8 + y * 0.6) / 1500.0 + 0.3) + 5.0 * np.cos(2 * math.pi * y / 3000.0)
    ey = 9.0 * np.cos(2 * math.pi * (x * 0.6 - y * 0.8) / 1500.0 + 1.1) + 5.0 * np.cos(2 * math.pi * x / 3000.0)
    return np.stack([ex, ey], axis=-1)


def stage_um(t_s: np.ndarray, rng: np.random.Generator, speed_um_s: float, range_um: float) -> np.ndarray:
    """Random waypoints within +-range_um visited at constant speed (like the simulator's stage)."""
    out = np.zeros((len(t_s), 2))
    position, waypoint = np.zeros(2), rng.uniform(-range_um, range_um, 2)
    for i in range(1, len(t_s)):
        remaining = speed_um_s * (t_s[i] - t_s[i - 1])
        while remaining > 0:
            to_go = waypoint - position
            distance = float(np.hypot(*to_go))
            if distance <= remaining:
                position, remaining = waypoint.copy(), remaining - distance
                waypoint = rng.uniform(-range_um, range_um, 2)
            else:
                position, remaining = position + to_go * remaining / distance, 0.0
        out[i] = position
    return out


class Scan:
    """One synthetic scan: true probe-on-tissue positions, kinematics and camera positions per frame."""

    def __init__(self, seconds: float = 6.0, seed: int = 1, stage_speed_um_s: float = 0.0) -> None:
        self.rng = np.random.default_rng(seed)
        self.t_s = np.arange(int(seconds * FPS)) / FPS
        tip = spiral_um(self.t_s)
        self.kinematic_um = tip
        tissue = stage_um(self.t_s, self.rng, stage_speed_um_s, 100.0) if stage_speed_um_s else np.zeros_like(tip)
        # The true tip is the kinematic one plus the mechanism's error; the tissue under it moves by `tissue`.
        self.true_um = tip + mechanism_error_um(tip) - tissue
        self.vision_sigma_um = 1.0
        self.vision_um = self.true_um + self.rng.normal(0.0, self.vision_sigma_um, tip.shape)
        self.valid = np.ones(len(self.t_s), dtype=bool)

    def run(self, config: PositionFilterConfig | None = None) -> tuple[list, np.ndarray]:
        """Feed every frame; returns the estimates and the error of each against the truth (relative to the start)."""
        position_filter = PositionFilter(config)
        estimates, errors = [], []
        for i, t_s in enumerate(self.t_s):
            vision = self.vision_um[i] if self.valid[i] else None
            estimate = position_filter.update(t_s, self.kinematic_um[i], vision, self.vision_sigma_um**2)
            if estimate is None:
                continue
            origin = np.asarray(position_filter.origin_um)
            relative = np.asarray(estimate.position_um) - origin
            errors.append(relative - (self.true_um[i] - self.true_um[0]))
            estimates.append(estimate)
        return estimates, np.array(errors)


def rms(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))


def test_kinematics_alone_err_by_the_mechanism_and_the_fused_estimate_by_the_camera() -> None:
    scan = Scan()
    kinematic_error = scan.kinematic_um - scan.kinematic_um[0] - (scan.true_um - scan.true_um[0])
    estimates, errors = scan.run()
    assert 8.0 < rms(kinematic_error) < 30.0
    # Within half as much again as the camera's own noise (the tissue may move at any time, so it is not averaged).
    assert rms(errors) < 1.5 * math.sqrt(2.0) * scan.vision_sigma_um, rms(errors)
    assert all(e.source is EstimateSource.vision for e in estimates)
    assert not any(e.transition for e in estimates)


@pytest.mark.parametrize("stage_speed_um_s", [0.0, 1250.0])
def test_the_errors_lie_within_the_stated_sigma(stage_speed_um_s: float) -> None:
    scan = Scan(seed=2, stage_speed_um_s=stage_speed_um_s)
    estimates, errors = scan.run()
    sigma = np.array([e.sigma_um for e in estimates])
    normalised = errors / sigma[:, None]
    # Per axis, a consistent filter's errors are standard normal once scaled by its sigma.
    assert 0.5 < float(np.sqrt(np.mean(normalised[1:] ** 2))) < 1.5
    assert float(np.mean(np.abs(normalised[1:]) < 2.0)) > 0.9
    assert not any(e.transition for e in estimates)


def test_a_camera_locked_on_the_bundle_is_left_for_the_kinematics_within_a_few_frames_and_taken_back() -> None:
    scan = Scan(seed=3)
    lock = (scan.t_s >= 2.0) & (scan.t_s < 3.0)
    first = int(np.flatnonzero(lock)[0])
    # Locked: the camera reports the position it had when the lock began, while the probe sweeps on; afterwards its
    # positions carry the offset the lock accumulated (its absolute value drifted).
    scan.vision_um[lock] = scan.vision_um[first]
    after = scan.t_s >= 3.0
    drift_um = scan.true_um[int(np.flatnonzero(after)[0])] - scan.vision_um[first]
    scan.vision_um[after] -= drift_um
    estimates, errors = scan.run()
    times = np.array([e.t_s for e in estimates])
    transitions = [(e.t_s, e.transition) for e in estimates if e.transition]
    assert [what for _, what in transitions] == [Transition.vision_diverged, Transition.vision_restored]
    assert transitions[0][0] - scan.t_s[first] <= 3.5 / FPS
    assert 0.0 < transitions[1][0] - 3.0 <= 8.0 / FPS
    during = (times > transitions[0][0]) & (times < transitions[1][0])
    assert all(e.source is EstimateSource.kinematics for e, d in zip(estimates, during) if d)
    # Never worse than the kinematics alone would be (the mechanism's error, tens of um); after the return the
    # camera's positions are measured from the estimate then, so the error stays what it was, without drifting.
    assert np.hypot(*errors.T).max() < 35.0, np.hypot(*errors.T).max()
    settled = errors[times > transitions[1][0] + 0.1]
    assert float(np.std(np.hypot(*settled.T))) < 2.0
    # The estimate stayed continuous across both changes of source: its offset from the kinematics never jumped.
    steps = np.hypot(*np.diff(np.array([e.offset_um for e in estimates]), axis=0).T)
    assert steps.max() < 10.0


def test_a_single_jumped_registration_is_not_followed() -> None:
    scan = Scan(seed=4)
    scan.vision_um[300] += (60.0, -40.0)
    estimates, errors = scan.run()
    assert np.hypot(*errors[295:305].T).max() < 5.0
    assert not any(e.transition for e in estimates)
    assert not estimates[300].vision_used


def test_no_registration_for_a_quarter_second_falls_back_to_the_kinematics_and_says_so() -> None:
    scan = Scan(seed=5)
    scan.valid[240:400] = False
    estimates, errors = scan.run()
    lost = [e for e in estimates if e.transition is Transition.vision_lost]
    assert len(lost) == 1 and lost[0].t_s == pytest.approx(scan.t_s[240 + 29])
    restored = [e for e in estimates if e.transition is Transition.vision_restored]
    assert len(restored) == 1 and restored[0].t_s > scan.t_s[400]
    gap = np.array([e.sigma_um for e in estimates[300:399]])
    # Its sigma in fallback is the kinematics' own: of the order of the mechanism's error, and it is honest.
    assert 8.0 < gap.min() and gap.max() < 60.0
    assert np.hypot(*errors[300:399].T).max() < 3.0 * gap.max()


def test_a_moving_stage_seen_by_a_good_camera_is_followed_without_falling_back() -> None:
    scan = Scan(seed=6, stage_speed_um_s=1250.0)
    estimates, errors = scan.run()
    assert rms(errors) < 1.8 * math.sqrt(2.0) * scan.vision_sigma_um
    assert not any(e.transition for e in estimates)


def test_a_camera_track_restarted_from_a_guess_is_measured_from_the_estimate() -> None:
    """A registration track re-anchored at a guessed position carries the guess's error in all its later positions;
    told so, the filter takes them relative to its own estimate, and only the estimate's own error at the restart (a
    few um) remains, not the guess's (47 um here); not told, the estimate follows the guess."""

    def worst_error_after_restart_um(told: bool) -> float:
        scan = Scan(seed=4)
        restart = int(np.flatnonzero(scan.t_s >= 2.0)[0])
        scan.vision_um[restart:] += np.array([40.0, -25.0])
        position_filter = PositionFilter()
        worst_um = 0.0
        for i, t_s in enumerate(scan.t_s):
            estimate = position_filter.update(
                t_s,
                scan.kinematic_um[i],
                scan.vision_um[i],
                scan.vision_sigma_um**2,
                vision_restarted=told and i == restart,
            )
            if estimate is not None and i >= restart:
                relative = np.asarray(estimate.position_um) - np.asarray(position_filter.origin_um)
                worst_um = max(worst_um, float(np.hypot(*(relative - (scan.true_um[i] - scan.true_um[0])))))
        return worst_um

    assert worst_error_after_restart_um(told=True) < 0.3 * math.hypot(40.0, -25.0)
    assert worst_error_after_restart_um(told=False) > 0.6 * math.hypot(40.0, -25.0)


def test_vision_variance_grows_as_the_peak_weakens() -> None:
    assert vision_variance_um2(0.95, 1.2) < vision_variance_um2(0.7, 1.2) < vision_variance_um2(0.5, 1.2)
    assert vision_variance_um2(None, 1.2) == vision_variance_um2(0.5, 1.2)
    assert math.sqrt(vision_variance_um2(1.0, 1.2)) == pytest.approx(0.6)


def test_bad_input_is_refused_naming_it() -> None:
    position_filter = PositionFilter()
    with pytest.raises(ValueError, match="vision_variance_um2"):
        position_filter.update(0.0, (0.0, 0.0), (0.0, 0.0), None)
    with pytest.raises(ValueError, match="kinematic_um"):
        position_filter.update(0.0, (math.nan, 0.0), (0.0, 0.0), 1.0)
    assert position_filter.update(0.0, (0.0, 0.0), None) is None
    position_filter.update(0.1, (0.0, 0.0), (0.0, 0.0), 1.0)
    with pytest.raises(ValueError, match="exposure order"):
        position_filter.update(0.05, (0.0, 0.0), (0.0, 0.0), 1.0)
