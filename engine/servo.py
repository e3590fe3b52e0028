"""Visual servoing: steer the scan so the probe's path over the tissue, as the mosaic measures it, follows the plan.

The tissue under the probe does not stay put: contact friction drags it along (the paper's breast tissue shrank a
1.1 mm spiral to a 0.94 mm mosaic) and the specimen may move. The mosaicker's integrated registrations measure the
probe's position relative to the tissue; comparing it with the planned point gives the error, and a correction added
to every planned setpoint drives the error back to zero. Model-free, as in the paper: nothing here knows the tissue.

Frames. Mosaic positions are in the image frame (x = column, y = row, um); setpoints in the drive frame. The paper's
mapping, with L drive um per mosaic um and phi the probe's rotation in the scanner (engine.probe_calibration fits
both):  [x_v, y_v] = L [[cos phi, sin phi], [-sin phi, cos phi]] [x_I, y_I].

The control law (rate form). The paper's gains, K_p = 10 /min and K_I = 0.4 /min^2, carry one more 1/time than a
position-form PI, so the law they describe makes the correction's RATE proportional to the error and its integral:

    d(correction)/dt = kp_per_s * e + ki_per_s2 * integral(e dt)        e = planned - measured (drive frame, um)

kp_per_s (1/s) sets how fast a standing error is closed (time constant 1 / kp_per_s); ki_per_s2 (1/s^2) removes the
error a constant-velocity disturbance would otherwise leave (a steady drift: the paper's probe, not quite normal to
the phantom, drifted in one direction). Read literally, the paper's numbers are kp_per_s = 10/60 = 0.167 /s and
ki_per_s2 = 0.4/3600 = 1.1e-4 /s^2: a 6 s time constant, as long as a whole 1 mm scan. On the plant model below
they leave the drag uncorrected (the spiral over the tissue stays 10 % small, as open loop), so the defaults were
tuned on that model instead (tests/test_servo.py): tissue dragged by 0.145 of the probe's excursion through a 0.3 s
lag, optionally on a stage moving at random within +-100 um at 1.25 mm/s; 120 fps measurements 8 ms late with
0.2 um noise; the simulator's 40 Hz position-controlled axes; a 1.1 mm spiral at 1 mm/s. With the defaults a
100 um step of the tissue is closed crossing zero by 1.6 %, the spiral's diameter over the dragged tissue is within
0.2 % of plan (open loop: 10 % small; RMS error 1.7 um against 41 um), and the RMS error under the moving stage is
23 um against 77 um open loop (29 um without the velocity lead below).

The servo trusts the mapping. It drives the measured path onto the plan, so a phi error turns the true path by as
much about the scan's start (an error of phi_error times the distance from it, which no gain removes): on the model,
2 deg (what the instrument's mechanical errors leave in a phi calibrated on tissue at rest) raises the RMS error under
the moving stage to 26 um; 6.5 deg (phi calibrated while the stage moved) to 49 um, worse than the target by far.

What turns the law into a controller:

* Delay compensation (a Smith predictor). A frame's position is measured at its exposure time but arrives ~8 ms
  later, and the axes take a few more ms to follow a setpoint; fed back as is, that delay forces a slow loop or an
  overshooting one. The servo keeps the history of the correction it applied, so each measurement gives the
  disturbance at its exposure time (error plus the correction then reaching the tip, actuation_lag_s earlier),
  and the controller acts on the error predicted for now: that disturbance minus the correction already commanded.
  The loop then behaves as if it had no delay: a longer processing delay costs tracking lag, not stability (on the
  model, 20 ms instead of 8 ms: RMS error 35 um under the moving stage, a step still crosses zero by only 3 %).
  actuation_lag_s must match the axes: the simulator's (40 Hz, damping 0.9) are matched best by 9 ms, and anything
  from 6.5 to 10.5 ms keeps a step's overshoot under 4.5 %; axes that follow at once want 0 (9 ms there: 22 %).
* Velocity lead: the predicted disturbance is extrapolated along its recent velocity over velocity_lead times the
  latency (processing delay + actuation lag + half the ramp + half a frame), which removes most of the lag behind a
  disturbance moving at constant speed. The velocity is the median of the last three differences over two frames,
  which neither turns frame-to-frame noise into an oscillation nor follows a single aberrant measurement. The lead
  is for fresh measurements only: it fades out as the median delay of the recent measurements grows from
  max_lead_delay_s to twice that. Extrapolated further, the velocity's noise and the axes' unmodelled dynamics grow
  into an oscillation (live on the simulated instrument, with frames arriving 15-30 ms after exposure, a full lead
  lost registration in most 1.1 mm scans; without it, they completed). The horizon uses that median, not each
  frame's own delay, so a jittery pipeline does not make the lead jump from frame to frame.
* Exact discretisation: each update closes the fraction 1 - exp(-kp_per_s dt) of the predicted error, so a longer
  gap between frames never makes an update overshoot.
* Holding on rejected registrations: the correction stays and nothing integrates.
* Releasing when the position estimate falls back to the kinematics (release()): the correction returns to zero,
  so a camera that cannot be trusted makes the scan open loop, never worse.
* Limits: each axis's correction stays within +-max_correction_um, and the correction never moves faster than
  max_correction_rate_um_s, so one bad frame cannot jerk the probe.
* Anti-windup by conditional integration: the integral of an axis stops growing while that axis's correction is at
  its limit and the error pushes further out, and while the rate limit holds the correction back. The engine, which
  clamps the final setpoint to the linear workspace, reports each clamp with notify_clamped(); at the next frame the
  servo pulls that axis's correction back to the edge (back-calculation), neither grows nor integrates it further
  outwards, and suspends the velocity lead (the motion measured then is the clamp's, not the tissue's).
* Smooth application: the 1 kHz loop reads correction_at(t). Each new correction is ramped in linearly over
  ramp_frames frame periods (longer if the rate limit needs it), so the setpoint stream has no steps: the motor
  controllers would pass a step of up to max_correction_rate_um_s / fps (25 um at 120 fps) straight to the levers.
  On the model, ramping over half a frame costs nothing against holding (22.7 against 22.9 um RMS under the
  moving stage); over a whole frame it adds 0.8 um.

Threads: update(), reset() and set_enabled() are called by the pipeline (one thread); correction_at(),
notify_clamped() and status may be used from the control thread or the UI at any time.

Over 400 lines because the control law, its delay compensation, limits, the correction ramp handed to the control
loop and the image-to-drive mapping are one feedback loop whose parts are tuned against each other.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np
from numpy.typing import ArrayLike
from pydantic import Field

from engine.clock import Clock
from engine.config import Strict
from engine.json_types import JsonDict

# The correction history needed by the delay compensation: ~1 s of updates at 120 fps, far more than any delay.
_HISTORY_POINTS = 256
# A gap between measurements counts as at most this many frame periods, so the servo resumes gently after a stall.
_MAX_STEP_FRAMES = 3.0
_ZERO = (0.0, 0.0)
# The lead's horizon uses the median delay of the last quarter second of measurements at 120 fps.
_DELAY_POINTS = 31
# The disturbance's velocity is the median of three differences over two frames each: five measurements.
_VELOCITY_POINTS = 5


class ServoConfig(Strict):
    """Gains and limits of the visual servo (rate-form PI, see the module docstring for the law and the units)."""

    kp_per_s: float = Field(250.0, gt=0, le=2000, description="correction rate per um of error: 1 / time constant")
    ki_per_s2: float = Field(100.0, ge=0, le=100_000, description="correction rate per um*s of integrated error")
    max_correction_um: float = Field(500.0, gt=0, le=3700, description="limit on each axis of the correction")
    max_correction_rate_um_s: float = Field(3000.0, gt=0, le=100_000, description="limit on the correction's speed")
    actuation_lag_s: float = Field(0.009, ge=0, le=0.1, description="setpoint-to-tip delay of the axes")
    ramp_frames: float = Field(0.5, ge=0, le=2, description="frame periods over which a new correction is ramped in")
    velocity_lead: float = Field(
        0.5, ge=0, le=1.5, description="fraction of the latency over which the disturbance's velocity is extrapolated"
    )
    max_lead_delay_s: float = Field(
        0.008,
        gt=0,
        le=0.1,
        description="measurement delay (median of recent frames) up to which the lead is used in full; it fades out "
        "linearly to nothing at twice this",
    )


class ImageToDrive:
    """The paper's similarity between mosaic (image) and drive coordinates, both in um, x right and y down.

    to_drive applies [x_v, y_v] = L [[cos phi, sin phi], [-sin phi, cos phi]] [x_I, y_I]; to_image is its exact
    inverse. Both take any array of shape (..., 2). With phi = +30 deg an image displacement along +x is a drive
    displacement L (cos 30, -sin 30).
    """

    def __init__(self, scale: float, phi_rad: float) -> None:
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive number (drive um per mosaic um), got {scale!r}")
        if not math.isfinite(phi_rad):
            raise ValueError(f"phi_rad must be finite, got {phi_rad!r}")
        self.scale = float(scale)
        self.phi_rad = float(phi_rad)
        c, s = math.cos(phi_rad), math.sin(phi_rad)
        self._to_drive = scale * np.array([[c, s], [-s, c]])
        self._to_image = np.array([[c, -s], [s, c]]) / scale

    @staticmethod
    def _points(xy_um: ArrayLike, name: str) -> np.ndarray:
        points = np.asarray(xy_um, dtype=float)
        if points.shape[-1:] != (2,):
            raise ValueError(f"{name} must have shape (..., 2), got {points.shape}")
        return points

    def to_drive(self, xy_image_um: ArrayLike) -> np.ndarray:
        return self._points(xy_image_um, "xy_image_um") @ self._to_drive.T

    def to_image(self, xy_drive_um: ArrayLike) -> np.ndarray:
        return self._points(xy_drive_um, "xy_drive_um") @ self._to_image.T


@dataclass(frozen=True, slots=True)
class ServoStatus:
    """What the UI shows of the servo; every vector is (x, y) in the drive frame.

    error_um: planned minus measured at the last accepted frame; predicted_error_um: what the controller acted on,
    the error expected now (delay-compensated and led, see the module docstring). integral_um_s: the integrated
    predicted error.
    correction_um: the correction being approached (correction_at() ramps towards it). saturated: an axis at
    +-max_correction_um; workspace_clamped: an axis the engine clamped since the previous frame (clamped_frames
    counts the frames that saw a clamp); rate_limited: the last update was held back by max_correction_rate_um_s.
    """

    enabled: bool
    updates: int
    rejected: int
    clamped_frames: int
    t_meas_s: float | None
    error_um: tuple[float, float]
    predicted_error_um: tuple[float, float]
    integral_um_s: tuple[float, float]
    correction_um: tuple[float, float]
    saturated: tuple[bool, bool]
    workspace_clamped: tuple[bool, bool]
    rate_limited: bool

    def to_dict(self) -> JsonDict:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class CorrectionRamp:
    """The applied correction: c0 at t0_s, moving linearly to c1 at t1_s, then held.

    Six numbers describe it completely, so the control loop can run in another process from a copy in shared memory
    (engine.control_process) and still apply the correction at each tick exactly as correction_at() would.
    """

    t0_s: float
    c0_um: tuple[float, float]
    t1_s: float
    c1_um: tuple[float, float]

    def at(self, t_s: float) -> tuple[float, float]:
        if t_s >= self.t1_s:
            return self.c1_um
        if t_s <= self.t0_s:
            return self.c0_um
        f = (t_s - self.t0_s) / (self.t1_s - self.t0_s)
        (x0, y0), (x1, y1) = self.c0_um, self.c1_um
        return (x0 + f * (x1 - x0), y0 + f * (y1 - y0))


def _vector(value: ArrayLike, name: str) -> np.ndarray:
    vector = np.asarray(value, dtype=float)
    if vector.shape != (2,):
        raise ValueError(f"{name} must be (x, y), got shape {vector.shape}")
    if not np.isfinite(vector).all():
        raise ValueError(f"{name} must be finite, got {vector.tolist()}")
    return vector


def _pair(vector: np.ndarray) -> tuple[float, float]:
    return (float(vector[0]), float(vector[1]))


class VisualServo:
    """The servo of one scan: fed one measurement per camera frame, read by the 1 kHz loop at any time.

    frame_period_s is the camera's (1 / fps): it is the integration step of the first frame and bounds the step
    after a gap. clock gives the time at which each measurement arrives, from which the new correction is ramped in.
    """

    def __init__(self, config: ServoConfig, clock: Clock, frame_period_s: float, enabled: bool = True) -> None:
        if not (math.isfinite(frame_period_s) and 0 < frame_period_s <= 1.0):
            raise ValueError(f"frame_period_s must be within (0, 1] s, got {frame_period_s!r}")
        self.config = config
        self._clock = clock
        self._frame_period_s = float(frame_period_s)
        self._ramp_s = config.ramp_frames * frame_period_s
        self._lead_latency_s = config.actuation_lag_s + (self._ramp_s + frame_period_s) / 2.0
        self._enabled = enabled
        self._clamp_lock = threading.Lock()
        self.on_ramp: Callable[[CorrectionRamp], None] | None = None
        """Told of every new ramp (on the thread that made it): how a control loop elsewhere gets the correction."""
        self.reset()

    # --- scan lifecycle ------------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Start of a scan: no correction, no integral, no history (applied at once: the probe is not scanning)."""
        now_s = self._clock.now_s()
        self._target_um = np.zeros(2)
        self._integral_um_s = np.zeros(2)
        self._last_t_meas_s: float | None = None
        self._history: deque[tuple[float, float, float]] = deque([(now_s, 0.0, 0.0)], maxlen=_HISTORY_POINTS)
        self._set_ramp(CorrectionRamp(now_s, _ZERO, now_s, _ZERO))
        self._disturbances: deque[tuple[float, np.ndarray]] = deque(maxlen=_VELOCITY_POINTS)
        self._delays_s: deque[float] = deque(maxlen=_DELAY_POINTS)
        self._updates = 0
        self._rejected = 0
        self._clamped_frames = 0
        self._saturated = (False, False)
        self._rate_limited = False
        with self._clamp_lock:
            self._clamp_excess_um = np.zeros(2)
        self._status = ServoStatus(
            enabled=self._enabled,
            updates=0,
            rejected=0,
            clamped_frames=0,
            t_meas_s=None,
            error_um=_ZERO,
            predicted_error_um=_ZERO,
            integral_um_s=_ZERO,
            correction_um=_ZERO,
            saturated=(False, False),
            workspace_clamped=(False, False),
            rate_limited=False,
        )

    @property
    def enabled(self) -> bool:
        return self._enabled

    def set_enabled(self, enabled: bool) -> None:
        """Closed loop (True) or open loop (False).

        Opening the loop mid-scan ramps the correction back to zero at the rate limit (never a jump) and clears the
        integral; closing it starts integrating afresh from the correction in place.
        """
        if enabled == self._enabled:
            return
        self._enabled = enabled
        self._integral_um_s = np.zeros(2)
        self._disturbances.clear()
        if not enabled:
            self._apply(np.zeros(2), self._clock.now_s())
        self._status = replace(self._status, enabled=enabled, integral_um_s=_ZERO, correction_um=_pair(self._target_um))

    # --- the 1 kHz side ------------------------------------------------------------------------------------------

    def correction_at(self, t_s: float) -> np.ndarray:
        """The correction (x, y) um, drive frame, to add to the planned setpoint at control time t_s."""
        return np.array(self._ramp.at(t_s))

    def notify_clamped(self, excess_um: ArrayLike) -> None:
        """The engine clamped the setpoint: excess_um = requested minus sent setpoint (x, y), zero on a free axis.

        At the next frame the correction of a clamped axis is pulled back by the excess last reported (to the edge
        the workspace allowed, so no correction piles up beyond it), and it neither grows nor integrates further in
        that direction. While the error keeps pushing outwards the correction therefore stays within one rate-limited
        frame step of the edge, and the setpoint on the edge.
        """
        excess = _vector(excess_um, "excess_um")
        with self._clamp_lock:
            self._clamp_excess_um = np.where(excess != 0, excess, self._clamp_excess_um)

    # --- the per-frame side --------------------------------------------------------------------------------------

    @property
    def status(self) -> ServoStatus:
        return self._status

    def update(
        self, t_meas_s: float, estimate_drive_um: ArrayLike, planned_drive_um: ArrayLike, valid: bool
    ) -> np.ndarray:
        """Feed one frame's measurement; returns the new correction (x, y) um (the value correction_at ramps to).

        t_meas_s: the frame's exposure time (clock seconds), strictly increasing; estimate_drive_um: the mosaic's
        position of the probe mapped into the drive frame; planned_drive_um: the planned point nearest in time to
        t_meas_s; valid: False when the registration was rejected (the servo then holds).
        """
        if not math.isfinite(t_meas_s):
            raise ValueError(f"t_meas_s must be finite, got {t_meas_s!r}")
        if self._last_t_meas_s is not None and t_meas_s <= self._last_t_meas_s:
            raise ValueError(f"t_meas_s must increase: {t_meas_s!r} s follows {self._last_t_meas_s!r} s")
        now_s = self._clock.now_s()
        if t_meas_s > now_s:
            raise ValueError(f"t_meas_s {t_meas_s!r} s is in the future (clock at {now_s!r} s)")
        dt_s = self._frame_period_s if self._last_t_meas_s is None else t_meas_s - self._last_t_meas_s
        dt_s = min(dt_s, _MAX_STEP_FRAMES * self._frame_period_s)
        self._last_t_meas_s = t_meas_s
        with self._clamp_lock:
            clamp_excess_um, self._clamp_excess_um = self._clamp_excess_um, np.zeros(2)
        if not self._enabled:
            return self._target_um.copy()
        if not valid:
            self._rejected += 1
            self._status = replace(self._status, rejected=self._rejected, t_meas_s=float(t_meas_s))
            return self._target_um.copy()

        error_um = _vector(planned_drive_um, "planned_drive_um") - _vector(estimate_drive_um, "estimate_drive_um")
        if clamp_excess_um.any():
            # While clamped, the measured motion is the clamp's, not the tissue's: do not lead along it.
            self._disturbances.clear()
            self._clamped_frames += 1
        applied_then_um = self._applied_at(t_meas_s - self.config.actuation_lag_s)
        disturbance_um = error_um + applied_then_um
        lead_s = self._lead_s(now_s - t_meas_s)
        predicted_um = disturbance_um + self._disturbance_velocity(disturbance_um, t_meas_s) * lead_s - self._target_um
        self._step(predicted_um, dt_s, clamp_excess_um, now_s)

        self._updates += 1
        self._status = ServoStatus(
            enabled=True,
            updates=self._updates,
            rejected=self._rejected,
            clamped_frames=self._clamped_frames,
            t_meas_s=float(t_meas_s),
            error_um=_pair(error_um),
            predicted_error_um=_pair(predicted_um),
            integral_um_s=_pair(self._integral_um_s),
            correction_um=_pair(self._target_um),
            saturated=self._saturated,
            workspace_clamped=(bool(clamp_excess_um[0]), bool(clamp_excess_um[1])),
            rate_limited=self._rate_limited,
        )
        return self._target_um.copy()

    def release(self, t_meas_s: float) -> np.ndarray:
        """The position estimate rests on the kinematics alone (engine.position_filter's fallback): they tell the
        servo nothing the plan does not, so the correction returns to zero (at the rate limit, never a jump) and the
        integral and the lead's history are cleared: the scan runs open loop until the camera is trusted again.
        t_meas_s: the frame's exposure time, as for update(); returns the correction being approached (zero)."""
        if not math.isfinite(t_meas_s):
            raise ValueError(f"t_meas_s must be finite, got {t_meas_s!r}")
        if self._last_t_meas_s is not None and t_meas_s <= self._last_t_meas_s:
            raise ValueError(f"t_meas_s must increase: {t_meas_s!r} s follows {self._last_t_meas_s!r} s")
        self._last_t_meas_s = t_meas_s
        with self._clamp_lock:
            self._clamp_excess_um = np.zeros(2)
        if self._enabled and (self._target_um.any() or self._integral_um_s.any()):
            self._integral_um_s = np.zeros(2)
            self._disturbances.clear()
            self._apply(np.zeros(2), self._clock.now_s())
            self._status = replace(self._status, integral_um_s=_ZERO, correction_um=_ZERO, t_meas_s=float(t_meas_s))
        return self._target_um.copy()

    def _step(self, predicted_um: np.ndarray, dt_s: float, clamp_excess_um: np.ndarray, now_s: float) -> None:
        """One rate-form PI step with the limits and conditional integration described in the module docstring."""
        cfg = self.config
        integral_um_s = self._integral_um_s + predicted_um * dt_s
        increment_um = -math.expm1(-cfg.kp_per_s * dt_s) * predicted_um + cfg.ki_per_s2 * integral_um_s * dt_s

        clamped_dir = np.sign(clamp_excess_um)
        outward = (clamped_dir != 0) & (np.sign(increment_um) == clamped_dir)
        increment_um[outward] = 0.0
        increment_um -= clamp_excess_um
        frozen = (clamped_dir != 0) & (np.sign(predicted_um) == clamped_dir)

        max_step_um = cfg.max_correction_rate_um_s * dt_s
        step_um = float(np.hypot(*increment_um))
        self._rate_limited = bool(step_um > max_step_um)
        if self._rate_limited:
            increment_um *= max_step_um / step_um
            frozen[:] = True

        requested_um = self._target_um + increment_um
        target_um = np.clip(requested_um, -cfg.max_correction_um, cfg.max_correction_um)
        limit_dir = np.sign(requested_um) * (target_um != requested_um)
        frozen |= (limit_dir != 0) & (np.sign(predicted_um) == limit_dir)
        self._saturated = (bool(limit_dir[0]), bool(limit_dir[1]))

        self._integral_um_s = np.where(frozen, self._integral_um_s, integral_um_s)
        self._apply(target_um, now_s)

    def _apply(self, target_um: np.ndarray, now_s: float) -> None:
        """Ramp from the correction applied now to target_um, no faster than the rate limit."""
        start_um = np.array(self._ramp.at(now_s))
        distance_um = float(np.hypot(*(target_um - start_um)))
        ramp_s = max(self._ramp_s, distance_um / self.config.max_correction_rate_um_s)
        self._target_um = target_um
        while self._history and self._history[-1][0] >= now_s:
            self._history.pop()
        self._history.append((now_s, *_pair(start_um)))
        self._history.append((now_s + ramp_s, *_pair(target_um)))
        self._set_ramp(CorrectionRamp(now_s, _pair(start_um), now_s + ramp_s, _pair(target_um)))

    def _set_ramp(self, ramp: CorrectionRamp) -> None:
        self._ramp = ramp
        if self.on_ramp is not None:
            self.on_ramp(ramp)

    @property
    def ramp(self) -> CorrectionRamp:
        """The correction being applied now and where it is going."""
        return self._ramp

    def _lead_s(self, delay_s: float) -> float:
        """How far ahead the disturbance is extrapolated: see "Velocity lead" in the module docstring."""
        self._delays_s.append(delay_s)
        typical_delay_s = float(np.median(self._delays_s))
        limit_s = self.config.max_lead_delay_s
        weight = min(max(2.0 - typical_delay_s / limit_s, 0.0), 1.0)
        return weight * self.config.velocity_lead * (typical_delay_s + self._lead_latency_s)

    def _disturbance_velocity(self, disturbance_um: np.ndarray, t_meas_s: float) -> np.ndarray:
        """Median of the last three velocities of the disturbance over two frames (zero until there are enough).

        Over two frames, because one-frame differences turn frame-to-frame noise into a lead that alternates with
        the frames (on the model: a sustained 4 um oscillation at half the frame rate when the delay is 4 or 20 ms);
        a median, so one aberrant measurement (a frame off and back) does not move the lead.
        """
        self._disturbances.append((t_meas_s, disturbance_um))
        if len(self._disturbances) < _VELOCITY_POINTS:
            return np.zeros(2)
        times = np.array([t for t, _ in self._disturbances])
        positions = np.array([d for _, d in self._disturbances])
        velocities = (positions[2:] - positions[:-2]) / (times[2:] - times[:-2])[:, None]
        return np.median(velocities, axis=0)

    def _applied_at(self, t_s: float) -> np.ndarray:
        """The correction that was being applied at t_s (held before the oldest and after the newest entry)."""
        history = np.array(self._history)
        return np.array([np.interp(t_s, history[:, 0], history[:, 1]), np.interp(t_s, history[:, 0], history[:, 2])])
