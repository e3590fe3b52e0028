"""The simulated servo axes and the mechanism's imperfections.

Each Faulhaber controller closes a position loop on its motor from the analog set-value: the output-shaft angle
follows the commanded angle (deg_per_v * volts) as a damped second-order system, limited in velocity and
acceleration, and is read back through hall-sensor increments. The tip then follows the instrument's kinematic model
plus a repeatable mechanical error (cam profile, lever and assembly tolerances: smooth over the workspace, median and
maximum as configured, like the paper's optically tracked 10.7 um median / <= 30 um) and a small non-repeatable jitter.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.sim.config import MechanicsSimConfig
from engine.config import ActuatorConfig, InstrumentConfig
from engine.kinematics import Kinematics
from engine.kinematics_tables import kinematics_tables


class ServoAxes:
    """Two position-controlled axes driven by analog set-values; integrates with a fixed internal step."""

    def __init__(self, actuator: ActuatorConfig, mechanics: MechanicsSimConfig) -> None:
        self._mech = mechanics
        self._deg_per_v = actuator.deg_per_v
        self._v_limit_v = actuator.v_limit_v
        self._increments_per_deg = actuator.increments_per_rev * actuator.gear_ratio / 360.0
        self._omega_rad_s = 2.0 * math.pi * self._mech.bandwidth_hz
        self.angle_deg = np.zeros(2)
        self.velocity_deg_s = np.zeros(2)
        self._command_deg = np.zeros(2)
        self.enabled = True

    def set_volts(self, v1_v: float, v2_v: float) -> None:
        volts = np.clip(np.array([v1_v, v2_v], dtype=float), -self._v_limit_v, self._v_limit_v)
        self._command_deg = volts * self._deg_per_v

    def hold(self) -> None:
        """Stop where the axes are now (the controller's quick stop): the command becomes the present angle."""
        self._command_deg = self.angle_deg.copy()

    @property
    def command_deg(self) -> np.ndarray:
        return self._command_deg.copy()

    def step(self, dt_s: float) -> None:
        """Advance the position loop by dt_s (semi-implicit Euler, stable for dt * omega << 1)."""
        if not self.enabled:
            self.velocity_deg_s[:] = 0.0
            return
        omega = self._omega_rad_s
        spring_deg_s2 = omega * omega * (self._command_deg - self.angle_deg)
        accel = spring_deg_s2 - 2.0 * self._mech.damping * omega * self.velocity_deg_s
        np.clip(accel, -self._mech.max_accel_deg_s2, self._mech.max_accel_deg_s2, out=accel)
        self.velocity_deg_s += accel * dt_s
        np.clip(self.velocity_deg_s, -self._mech.max_speed_deg_s, self._mech.max_speed_deg_s, out=self.velocity_deg_s)
        self.angle_deg += self.velocity_deg_s * dt_s

    def measured_deg(self) -> tuple[float, float]:
        """Angles as the hall-sensor encoders report them (quantised to whole motor increments)."""
        quantised = np.round(self.angle_deg * self._increments_per_deg) / self._increments_per_deg
        return float(quantised[0]), float(quantised[1])


class MechanicalError:
    """A smooth, repeatable tip error field over the workspace, scaled to the configured median and bounded by the max.

    Built from a few random plane waves (wavelengths 1-4 mm) so that neighbouring points err alike, as a cam profile
    or lever tolerance would; deterministic for a seed.
    """

    _WAVES = 6

    def __init__(self, config: InstrumentConfig, mech: MechanicsSimConfig, rng: np.random.Generator) -> None:
        self._max_um = mech.error_max_um
        wavelengths_um = rng.uniform(1000.0, 4000.0, self._WAVES)
        directions = rng.uniform(0.0, 2.0 * math.pi, self._WAVES)
        self._k = np.stack([np.cos(directions), np.sin(directions)], axis=1) * (2.0 * math.pi / wavelengths_um)[:, None]
        self._phase = rng.uniform(0.0, 2.0 * math.pi, (2, self._WAVES))
        self._waves = [
            (float(kx), float(ky), float(px), float(py))
            for (kx, ky), px, py in zip(self._k, self._phase[0], self._phase[1])
        ]
        self._scale = 1.0
        if mech.error_median_um > 0:
            hx, hy = config.workspace.half_width_x_um, config.workspace.half_width_y_um
            gx, gy = np.meshgrid(np.linspace(-hx, hx, 41), np.linspace(-hy, hy, 41))
            raw = self._raw(np.stack([gx.ravel(), gy.ravel()], axis=1))
            self._scale = mech.error_median_um / float(np.median(np.linalg.norm(raw, axis=1)))
        else:
            self._scale = 0.0

    def _raw(self, tip_um: np.ndarray) -> np.ndarray:
        arg = tip_um @ self._k.T
        ex = np.cos(arg + self._phase[0]).sum(axis=-1)
        ey = np.cos(arg + self._phase[1]).sum(axis=-1)
        return np.stack([ex, ey], axis=-1)

    def error_um(self, tip_um: np.ndarray) -> np.ndarray:
        """Error to add to the nominal tip position (..., 2); magnitude soft-limited to error_max_um."""
        tip_um = np.asarray(tip_um, dtype=float)
        if tip_um.shape == (2,):
            return np.array(self._error_at(float(tip_um[0]), float(tip_um[1])))
        error = self._raw(tip_um) * self._scale
        if self._max_um <= 0:
            return error * 0.0
        magnitude = np.linalg.norm(error, axis=-1, keepdims=True)
        limited = self._max_um * np.tanh(magnitude / self._max_um)
        return np.where(magnitude > 0, error * limited / np.maximum(magnitude, 1e-12), 0.0)

    def _error_at(self, x_um: float, y_um: float) -> tuple[float, float]:
        """error_um() of one point in plain floats: the physics asks for one at every step, where numpy's per-call
        overhead would cost some 60 us."""
        if self._max_um <= 0:
            return 0.0, 0.0
        ex = ey = 0.0
        for kx, ky, phase_x, phase_y in self._waves:
            arg = kx * x_um + ky * y_um
            ex += math.cos(arg + phase_x)
            ey += math.cos(arg + phase_y)
        ex, ey = ex * self._scale, ey * self._scale
        magnitude = math.hypot(ex, ey)
        if magnitude <= 0:
            return 0.0, 0.0
        factor = self._max_um * math.tanh(magnitude / self._max_um) / max(magnitude, 1e-12)
        return ex * factor, ey * factor


class TipMechanism:
    """Motor angles -> true tip position: the kinematic model plus the mechanism's errors.

    The nominal position of one pair of angles comes from the kinematics' forward table (engine.kinematics_tables:
    within 0.05 um of the exact model, far below the mechanism's own errors), because the physics asks for it at
    every step: the exact model's numpy calls made it about 30 % of a core at 1 kHz.
    """

    def __init__(
        self, config: InstrumentConfig, mechanics: MechanicsSimConfig, kinematics: Kinematics, rng: np.random.Generator
    ) -> None:
        self._kinematics = kinematics
        self._forward = kinematics_tables(config)[1]
        self._error = MechanicalError(config, mechanics, rng)
        self._jitter_um = mechanics.jitter_um
        self._rng = rng

    def tip_um(self, angle_deg: np.ndarray) -> np.ndarray:
        angles = np.asarray(angle_deg, dtype=float)
        if angles.shape == (2,):
            nominal = np.array(self._forward.tip_um(float(angles[0]), float(angles[1])))
        else:
            nominal = self._kinematics.motor_deg_to_tip_um(angles)
        jitter = self._rng.normal(0.0, self._jitter_um, 2) if self._jitter_um > 0 else 0.0
        return nominal + self._error.error_um(nominal) + jitter
