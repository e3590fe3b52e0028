"""How the tissue under the probe moves: elastic drag by contact friction, and an optional motorised stage.

Drag: the probe presses on the tissue, and friction drags the surface along; the tissue's elasticity pulls it back.
A first-order visco-elastic model captures what matters for mosaicking: the surface displacement relaxes towards
drag_gain times the probe's excursion from where contact began, with time constant drag_time_constant_s. The probe's
path relative to the tissue is then shrunk by about (1 - drag_gain): the paper's ex vivo breast tissue turned a
planned 1.1 mm spiral into a 0.94 mm mosaic (drag_gain 0.145).

Stage: a random walk of waypoints drawn uniformly within +-range of the start, visited in turn at constant speed,
like the paper's motorised stage moving "randomly within +-100 um at 1 mm/s".
"""

from __future__ import annotations

import math

import numpy as np

from drivers.sim.config import TissueSimConfig


class TissueDrag:
    """Visco-elastic surface displacement (um, drive frame) caused by the probe's contact friction."""

    def __init__(self, config: TissueSimConfig) -> None:
        self._gain = config.drag_gain if config.deformation else 0.0
        self._tau_s = config.drag_time_constant_s
        self._anchor_um: np.ndarray | None = None
        self.displacement_um = np.zeros(2)

    def reset_contact(self, tip_um: np.ndarray) -> None:
        """Contact (re)established at tip_um: the tissue relaxes and this becomes the neutral point."""
        self._anchor_um = np.array(tip_um, dtype=float)
        self.displacement_um = np.zeros(2)

    def step(self, tip_um: np.ndarray, dt_s: float) -> None:
        if self._gain == 0.0:
            return
        if self._anchor_um is None:
            self.reset_contact(tip_um)
        target = self._gain * (tip_um - self._anchor_um)
        alpha = 1.0 - math.exp(-dt_s / self._tau_s)
        self.displacement_um += alpha * (target - self.displacement_um)


class StageMotion:
    """Random waypoint motion of the specimen stage within +-range_um at speed_um_s (um, drive frame)."""

    def __init__(self, config: TissueSimConfig, rng: np.random.Generator) -> None:
        self._speed_um_s = config.disturbance_speed_um_s
        self._range_um = config.disturbance_range_um
        self._rng = rng
        self.displacement_um = np.zeros(2)
        self._waypoint_um = self._next_waypoint()
        self.running = True

    @property
    def active(self) -> bool:
        """Moving: configured with a speed and a range, and switched on (the operator starts it for an experiment)."""
        return self.running and self._speed_um_s > 0 and self._range_um > 0

    def _next_waypoint(self) -> np.ndarray:
        return self._rng.uniform(-self._range_um, self._range_um, 2)

    def step(self, dt_s: float) -> None:
        if not self.active:
            return
        remaining_um = self._speed_um_s * dt_s
        while remaining_um > 0:
            to_go = self._waypoint_um - self.displacement_um
            distance_um = float(np.hypot(*to_go))
            if distance_um <= remaining_um:
                self.displacement_um = self._waypoint_um.copy()
                remaining_um -= distance_um
                self._waypoint_um = self._next_waypoint()
            else:
                self.displacement_um += to_go * (remaining_um / distance_um)
                remaining_um = 0.0
