"""The set-point arithmetic of one control tick: planned point + correction -> workspace -> volts.

Kept apart from the engine so that the very same code runs wherever the 1 kHz loop runs: inline in the engine's
tick (virtual clock, or a live loop on a thread) or in the control loop's own process (engine.control_process), which
holds nothing of the engine but this, the current motion program and the servo's correction ramp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from engine.config import InstrumentConfig
from engine.kinematics_tables import kinematics_tables
from engine.motion import clamp_to_workspace


@dataclass(frozen=True, slots=True)
class Setpoint:
    """What one tick sends: the commanded tip (um, drive frame), the part of the request the workspace cut off
    (requested minus commanded, zero on a free axis; the servo's anti-windup needs it) and the two volts."""

    commanded_um: np.ndarray
    excess_um: np.ndarray
    v1_v: float
    v2_v: float

    @property
    def clamped(self) -> bool:
        return bool(self.excess_um[0] != 0.0 or self.excess_um[1] != 0.0)


class SetpointKernel:
    """Turns a requested tip position into the analog output's two voltages for one instrument's geometry."""

    def __init__(self, config: InstrumentConfig) -> None:
        self._inverse, _ = kinematics_tables(config)
        self._half_x_um = config.workspace.half_width_x_um
        self._half_y_um = config.workspace.half_width_y_um
        self._limit_v = config.actuator.v_limit_v

    def setpoint(self, planned_um: np.ndarray, correction_um: np.ndarray) -> Setpoint:
        requested = planned_um + correction_um
        commanded, clamped = clamp_to_workspace(requested, self._half_x_um, self._half_y_um)
        excess = requested - commanded if clamped else np.zeros(2)
        v1, v2 = self._inverse.volts(float(commanded[0]), float(commanded[1]))
        limit = self._limit_v
        return Setpoint(commanded, excess, min(max(v1, -limit), limit), min(max(v2, -limit), limit))
