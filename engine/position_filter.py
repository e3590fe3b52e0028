"""Where the probe is on the tissue: the kinematics and the camera's registrations fused by a Kalman filter.

Two sources say where the probe is, and each fails differently. The kinematics (encoder readback through the forward
model, the commanded tip where no readback brackets the time) never drift, but they carry the mechanism's repeatable
error (the paper's: median about 10 um, at most 30 um) and know nothing of the tissue, which the probe drags and the
specimen stage may move. The mosaic's registrations see the probe move over the tissue itself, to a micrometre on
tissue with texture at the probe's scale, but they can drift, jump, or lock onto the fibre bundle's own pattern (which
does not move with the tissue) and then report no motion at all while the probe sweeps a millimetre.

The filter's state is what separates the two: the tissue offset d (x, y) = probe on the tissue minus kinematic tip,
and its velocity v, in the drive frame, um, relative to the scan's first accepted frame. Its model: v is a
first-order Gauss-Markov process (tissue_speed_um_s, tissue_velocity_time_s: a specimen stage's straight runs, the
drag's lag), d integrates v and relaxes towards zero over offset_relaxation_s (tissue is tethered; with no camera the
estimate returns to the kinematics), and the mechanism's error adds a slow random walk to d as the probe travels
(mechanism_error_median_um over mechanism_error_length_um). A registration at exposure time t measures kin(t) + d(t)
with its own variance (see vision_variance_um2); frames arrive in exposure order, some ms after the exposure, and
the filter is stepped to each exposure time with the kinematics at that time (from the engine's readback history),
so the processing delay costs nothing here (the servo compensates its own, engine.servo). The estimate is
kin(t) + d(t), with its 1-sigma.

The divergence monitor decides what the camera is worth. A registration is suspect when
  * it departs from the prediction beyond what the tissue model allows (normalised innovation above innovation_gate,
    allowing besides for the tissue turning at tissue_speed_um_s since the previous frame),
  * or the camera sees almost none of the motion the kinematics made since the previous registration (less than
    stuck_fraction of at least min_motion_um): tissue that moves with the probe over several frames is not tissue
    motion, it is a registration locked onto the bundle's pattern.
A suspect registration is not fused. After suspect_frames suspect registrations in a row, or no usable frame for
coast_frames frames, the estimate falls back to the kinematics (source "kinematics": d relaxes to zero, its sigma
grows to the mechanism's and tissue_offset_um, over fallback_relaxation_s), which a servo on a still specimen can
never do worse than. It returns when return_frames consecutive registrations move as the kinematics and the tissue
model say (neither stuck nor beyond the gate in their increments); the camera's positions are then re-referenced to
the estimate (their absolute value drifted while they were not trusted), so the return is seamless. A camera that
diverged before in the scan must agree for longer: return_frames doubles with each divergence (up to
max_return_frames), so registrations that keep failing (smooth tissue, a bundle pattern that wins now and then) leave
the estimate on the kinematics rather than on a camera that is right only between its failures.

Source: "vision" while registrations are fused and dominate the estimate (position gain at least vision_gain), "fused"
while they are fused with less weight or a few frames were bridged, "kinematics" in fallback.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
from numpy.typing import ArrayLike
from pydantic import Field

from engine.config import Strict

# The median of a 2-D isotropic Gaussian's length is sigma * sqrt(2 ln 2): the per-axis sigma of a median error.
_RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))


class PositionFilterConfig(Strict):
    """The tissue-motion model, the mechanism's specified error and the divergence monitor's thresholds."""

    mechanism_error_median_um: float = Field(
        10.0, gt=0, le=200, description="the mechanism's specified repeatable tip error, median over the workspace"
    )
    mechanism_error_max_um: float = Field(30.0, gt=0, le=500, description="the mechanism's specified largest error")
    mechanism_error_length_um: float = Field(
        1000.0, gt=0, le=100_000, description="travel over which the mechanism's error changes by its median"
    )
    tissue_speed_um_s: float = Field(1500.0, gt=0, le=100_000, description="RMS speed of tissue motion allowed for")
    tissue_velocity_time_s: float = Field(0.1, gt=0, le=100, description="how long a tissue velocity persists")
    tissue_offset_um: float = Field(
        25.0,
        gt=0,
        le=10_000,
        description="RMS offset of the tissue from where the kinematics put the probe that an estimate without the "
        "camera allows for (a still specimen's drag), beside the mechanism's error",
    )
    offset_relaxation_s: float = Field(
        1.0, gt=0, le=1000, description="time over which the tissue offset returns to zero without the camera"
    )
    fallback_relaxation_s: float = Field(
        0.25, gt=0, le=1000, description="time over which the tissue offset returns to zero in fallback"
    )
    vision_gain: float = Field(0.8, gt=0, lt=1, description="position gain from which the source is 'vision'")
    innovation_gate: float = Field(
        13.8, gt=0, le=1000, description="normalised innovation (2 dof chi-square) above which a frame is suspect"
    )
    stuck_fraction: float = Field(
        0.2, ge=0, lt=1, description="fraction of the kinematic motion below which the camera is deemed stuck"
    )
    min_motion_um: float = Field(
        3.0, gt=0, le=1000, description="kinematic motion between registrations needed to judge a stuck camera"
    )
    suspect_frames: int = Field(3, ge=1, le=1000, description="suspect registrations in a row before falling back")
    coast_frames: int = Field(30, ge=1, le=100_000, description="frames without a registration before falling back")
    return_frames: int = Field(
        6,
        ge=1,
        le=1000,
        description="agreeing registrations in a row before returning; doubled after each divergence of the scan",
    )
    max_return_frames: int = Field(
        240, ge=1, le=100_000, description="the most agreeing registrations a return can ask for"
    )

    @property
    def mechanism_sigma_um(self) -> float:
        """Per-axis sigma of the mechanism's error between two points of a scan (the difference of two errors)."""
        return math.sqrt(2.0) * self.mechanism_error_median_um / _RAYLEIGH_MEDIAN


class EstimateSource(str, Enum):
    """Which information the position estimate rests on (what the console shows beside its confidence)."""

    vision = "vision"
    fused = "fused"
    kinematics = "kinematics"


class Transition(str, Enum):
    """A change of trust the filter reports with an estimate (the engine turns it into an event)."""

    vision_diverged = "vision_diverged"
    """Registrations disagreed with the kinematics beyond what tissue motion explains: fell back to kinematics."""
    vision_lost = "vision_lost"
    """No usable registration for coast_frames frames: fell back to kinematics."""
    vision_restored = "vision_restored"
    """Registrations agree with the kinematics again: the camera is trusted again."""


@dataclass(frozen=True, slots=True)
class PositionEstimate:
    """The probe's position on the tissue at one exposure time (drive frame, um, relative to the scan's start).

    position_um = kinematic_um + offset_um; sigma_um: its 1-sigma per axis (RMS of the two); velocity_um_s: the
    tissue offset's velocity; transition: set on the estimate at which the source changed to or from kinematics.
    """

    t_s: float
    position_um: tuple[float, float]
    kinematic_um: tuple[float, float]
    offset_um: tuple[float, float]
    velocity_um_s: tuple[float, float]
    sigma_um: float
    source: EstimateSource
    vision_used: bool
    transition: Transition | None


def vision_variance_um2(quality: float | None, um_per_px: float) -> float:
    """Variance (um^2, per axis) of a registration's position from its quality (peak NCC, 0-1).

    A perfect peak still leaves the sub-pixel fit's and the keyframe chain's error, about half a working pixel; the
    error grows as the peak weakens (at quality 0.5, the registrar's acceptance limit, about 3 px). Unknown quality
    (a relocalised or anchored frame) counts as the acceptance limit.
    """
    q = 0.5 if quality is None or not math.isfinite(quality) else min(max(quality, 0.0), 1.0)
    sigma_px = 0.5 + 5.0 * (1.0 - q)
    return (sigma_px * um_per_px) ** 2


def _vector(value: ArrayLike, name: str) -> np.ndarray:
    vector = np.asarray(value, dtype=float)
    if vector.shape != (2,) or not np.isfinite(vector).all():
        raise ValueError(f"{name} must be a finite (x, y), got {np.asarray(value).tolist()}")
    return vector


def _pair(vector: np.ndarray) -> tuple[float, float]:
    return (float(vector[0]), float(vector[1]))


_H = np.hstack([np.eye(2), np.zeros((2, 2))])


class PositionFilter:
    """The fused estimate of one scan, fed one call per camera frame in exposure order (see the module docstring).

    Not thread-safe: the acquisition feeds it; readers take the PositionEstimate it returns (immutable).
    """

    def __init__(self, config: PositionFilterConfig | None = None) -> None:
        self.config = config or PositionFilterConfig()
        self.reset()

    def reset(self) -> None:
        """A new scan: no origin yet (the first registration sets it), the camera trusted."""
        self._x = np.zeros(4)
        self._p = np.zeros((4, 4))
        self._t_s: float | None = None
        self._dt_s = 0.0
        self._origin_kin_um: np.ndarray | None = None
        self._origin_vision_um = np.zeros(2)
        self._last_kin_um = np.zeros(2)
        self._prev_vision: tuple[np.ndarray, np.ndarray] | None = None
        self._fallback = False
        self._suspect_run = 0
        self._missing_run = 0
        self._agree_run = 0
        self._divergences = 0

    @property
    def origin_um(self) -> tuple[float, float] | None:
        """The kinematic tip at the scan's first registration: the origin of the estimate relative to the scan."""
        return None if self._origin_kin_um is None else _pair(self._origin_kin_um)

    def update(
        self,
        t_s: float,
        kinematic_um: ArrayLike,
        vision_um: ArrayLike | None,
        vision_variance_um2: float | None = None,
        vision_restarted: bool = False,
    ) -> PositionEstimate | None:
        """One frame: the kinematic tip at its exposure time t_s and, if the frame was registered, the camera's
        position with its variance (um^2 per axis); all in the drive frame, absolute um. Returns the estimate at t_s,
        or None before the first registration (which sets the origin of both). vision_restarted: the camera's track
        restarted at this frame from a guessed position (a re-anchored registration track), so its positions from now
        on are measured from where the estimate says the probe is: the guess neither moves the estimate nor, through
        the frames registered against it, drags it later."""
        if not math.isfinite(t_s):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        if self._t_s is not None and t_s < self._t_s:
            raise ValueError(f"frames must come in exposure order: {t_s!r} s follows {self._t_s!r} s")
        kin_abs = _vector(kinematic_um, "kinematic_um")
        vision_abs = None if vision_um is None else _vector(vision_um, "vision_um")
        if vision_abs is not None:
            if vision_variance_um2 is None or not (math.isfinite(vision_variance_um2) and vision_variance_um2 > 0):
                raise ValueError(f"vision_variance_um2 must be a positive number, got {vision_variance_um2!r}")
        if self._origin_kin_um is None:
            if vision_abs is None:
                return None
            return self._start(t_s, kin_abs, vision_abs)
        kin = kin_abs - self._origin_kin_um
        self._predict(t_s, kin)
        if vision_abs is None:
            return self._without_vision(t_s, kin)
        vision = vision_abs - self._origin_vision_um
        assert vision_variance_um2 is not None
        if vision_restarted:
            self._rebase_vision(kin, vision)
            source = EstimateSource.kinematics if self._fallback else EstimateSource.fused
            return self._estimate(t_s, kin, source, False, None)
        if self._fallback:
            return self._in_fallback(t_s, kin, vision, vision_variance_um2)
        return self._fuse(t_s, kin, vision, vision_variance_um2)

    # --- the steps -------------------------------------------------------------------------------------------------

    def _start(self, t_s: float, kin_abs: np.ndarray, vision_abs: np.ndarray) -> PositionEstimate:
        self._origin_kin_um = kin_abs.copy()
        self._origin_vision_um = vision_abs.copy()
        self._t_s = t_s
        self._x = np.zeros(4)
        # Both are relative to this instant, so the offset is zero exactly; the tissue may be moving already.
        self._p = np.diag([0.0, 0.0, self.config.tissue_speed_um_s**2, self.config.tissue_speed_um_s**2])
        self._prev_vision = (np.zeros(2), np.zeros(2))
        return self._estimate(t_s, np.zeros(2), EstimateSource.vision, True, None)

    def _predict(self, t_s: float, kin: np.ndarray) -> None:
        """Step the tissue model from the previous frame to t_s (the probe travelled from the last kinematics)."""
        cfg = self.config
        assert self._t_s is not None
        dt = t_s - self._t_s
        self._dt_s = dt
        travel_um = float(np.hypot(*(kin - self._last_kin_um)))
        self._t_s = t_s
        self._last_kin_um = kin
        if dt <= 0.0 and travel_um == 0.0:
            return
        tau = cfg.tissue_velocity_time_s
        a = math.exp(-dt / tau)
        r = math.exp(-dt / (cfg.fallback_relaxation_s if self._fallback else cfg.offset_relaxation_s))
        f = np.eye(4)
        f[0, 0] = f[1, 1] = r
        f[0, 2] = f[1, 3] = tau * (1.0 - a)
        f[2, 2] = f[3, 3] = a
        q_vv = cfg.tissue_speed_um_s**2 * (1.0 - a * a)
        mechanism_um2 = cfg.mechanism_sigma_um**2 * travel_um / cfg.mechanism_error_length_um
        q = np.zeros((4, 4))
        for i, j in ((0, 2), (1, 3)):
            q[j, j] = q_vv
            q[i, i] = q_vv * dt * dt / 3.0 + mechanism_um2
            q[i, j] = q[j, i] = q_vv * dt / 2.0
        self._x = f @ self._x
        self._p = f @ self._p @ f.T + q
        if self._fallback:
            self._bound_offset_variance()

    def _bound_offset_variance(self) -> None:
        """Without the camera the offset's variance tends to the kinematics' own (mechanism and tissue), no more."""
        cfg = self.config
        limit = cfg.mechanism_sigma_um**2 + cfg.tissue_offset_um**2
        for i in (0, 1):
            if self._p[i, i] > limit:
                scale = math.sqrt(limit / self._p[i, i])
                self._p[i, :] *= scale
                self._p[:, i] *= scale

    def _without_vision(self, t_s: float, kin: np.ndarray) -> PositionEstimate:
        self._missing_run += 1
        transition = None
        if not self._fallback and self._missing_run >= self.config.coast_frames:
            transition = self._enter_fallback(Transition.vision_lost)
        source = EstimateSource.kinematics if self._fallback else EstimateSource.fused
        return self._estimate(t_s, kin, source, False, transition)

    def _fuse(self, t_s: float, kin: np.ndarray, vision: np.ndarray, variance_um2: float) -> PositionEstimate:
        r = np.eye(2) * variance_um2
        innovation = vision - kin - self._x[:2]
        s = self._p[:2, :2] + r
        nis = self._gated_nis(innovation, s)
        stuck = self._stuck(kin, vision)
        self._prev_vision = (kin, vision)
        if nis > self.config.innovation_gate or stuck:
            self._suspect_run += 1
            self._missing_run += 1
            transition = None
            if self._suspect_run >= self.config.suspect_frames:
                transition = self._enter_fallback(Transition.vision_diverged)
            source = EstimateSource.kinematics if self._fallback else EstimateSource.fused
            return self._estimate(t_s, kin, source, False, transition)
        self._suspect_run = 0
        self._missing_run = 0
        return self._estimate(t_s, kin, self._correct(innovation, r, s), True, None)

    def _gated_nis(self, innovation: np.ndarray, s: np.ndarray) -> float:
        """The normalised innovation, allowing for a manoeuvre: tissue turning at full speed since the previous frame
        (a stage at a waypoint), which the Gauss-Markov model, tuned for the motion in between, calls improbable."""
        manoeuvre_um = self.config.tissue_speed_um_s * self._dt_s
        return float(innovation @ np.linalg.solve(s + np.eye(2) * manoeuvre_um**2, innovation))

    def _correct(self, innovation: np.ndarray, r: np.ndarray, s: np.ndarray) -> EstimateSource:
        """The Kalman update with one registration (Joseph form); the source it makes the estimate."""
        gain = self._p[:, :2] @ np.linalg.inv(s)
        self._x = self._x + gain @ innovation
        i_kh = np.eye(4) - gain @ _H
        self._p = i_kh @ self._p @ i_kh.T + gain @ r @ gain.T
        dominant = float(np.trace(gain[:2])) / 2.0 >= self.config.vision_gain
        return EstimateSource.vision if dominant else EstimateSource.fused

    def _in_fallback(self, t_s: float, kin: np.ndarray, vision: np.ndarray, variance_um2: float) -> PositionEstimate:
        """In fallback: does the camera move as the kinematics and the tissue model say? Enough agreement in a row
        and the camera's positions are re-referenced to the estimate, and trusted again."""
        agrees = False
        if self._prev_vision is not None and not self._stuck(kin, vision):
            kin_prev, vision_prev = self._prev_vision
            residual = (vision - vision_prev) - (kin - kin_prev)
            # Two registrations' noise and the tissue moving at up to tissue_speed_um_s in between.
            spread_um2 = 2.0 * variance_um2 + (self.config.tissue_speed_um_s * self._dt_s) ** 2
            agrees = float(residual @ residual) / spread_um2 <= self.config.innovation_gate
        self._prev_vision = (kin, vision)
        self._agree_run = self._agree_run + 1 if agrees else 0
        needed = min(self.config.return_frames * 2 ** max(self._divergences - 1, 0), self.config.max_return_frames)
        if self._agree_run < needed:
            return self._estimate(t_s, kin, EstimateSource.kinematics, False, None)
        self._fallback = False
        self._agree_run = 0
        self._suspect_run = 0
        self._missing_run = 0
        # The camera's positions drifted while not trusted: from now on they are measured from where the estimate
        # says the probe is.
        self._rebase_vision(kin, vision)
        return self._estimate(t_s, kin, EstimateSource.fused, True, Transition.vision_restored)

    def _rebase_vision(self, kin: np.ndarray, vision: np.ndarray) -> None:
        """Measure the camera's positions from where the estimate puts the probe now."""
        self._origin_vision_um = self._origin_vision_um + (vision - kin - self._x[:2])
        self._prev_vision = (kin, kin + self._x[:2])

    def _enter_fallback(self, why: Transition) -> Transition:
        self._fallback = True
        self._divergences += why is Transition.vision_diverged
        self._agree_run = 0
        self._bound_offset_variance()
        return why

    def _stuck(self, kin: np.ndarray, vision: np.ndarray) -> bool:
        """The camera saw less than stuck_fraction of the kinematics' motion since the previous registration."""
        if self._prev_vision is None:
            return False
        kin_prev, vision_prev = self._prev_vision
        moved_um = float(np.hypot(*(kin - kin_prev)))
        if moved_um < self.config.min_motion_um:
            return False
        return float(np.hypot(*(vision - vision_prev))) < self.config.stuck_fraction * moved_um

    def _estimate(
        self, t_s: float, kin: np.ndarray, source: EstimateSource, used: bool, transition: Transition | None
    ) -> PositionEstimate:
        sigma_um = math.sqrt(max(float(self._p[0, 0] + self._p[1, 1]), 0.0) / 2.0)
        origin = self._origin_kin_um if self._origin_kin_um is not None else np.zeros(2)
        return PositionEstimate(
            t_s=float(t_s),
            position_um=_pair(origin + kin + self._x[:2]),
            kinematic_um=_pair(origin + kin),
            offset_um=_pair(self._x[:2]),
            velocity_um_s=_pair(self._x[2:]),
            sigma_um=sigma_um,
            source=source,
            vision_used=used,
            transition=transition,
        )
