"""The simulated physical world: servo axes, tube and tip, tissue under the probe, and laser marks.

SimWorld advances on the instrument's clock with a fixed physics step. The simulated devices (drivers.sim.devices)
are the only way the engine reaches it; ground truth is exposed through SimTruth, which only tests, metrics and
recording tools hold.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.sim.config import SimulationConfig
from drivers.sim.mechanics import ServoAxes, TipMechanism
from drivers.sim.tissue import TissueMap
from drivers.sim.tissue_motion import StageMotion, TissueDrag
from engine.config import InstrumentConfig
from engine.kinematics import Kinematics


@dataclass(frozen=True, slots=True)
class LaserShot:
    """One delivered pulse, in ground-truth coordinates."""

    t_s: float
    spot_drive_um: tuple[float, float]
    spot_tissue_um: tuple[float, float]


class SimWorld:
    """Physics of the simulated instrument, stepped at physics_hz (the DAQ rate by default)."""

    HISTORY_S = 0.25

    def __init__(
        self,
        config: InstrumentConfig,
        simulation: SimulationConfig,
        tissue: TissueMap,
        seed: int,
        physics_hz: float | None = None,
    ) -> None:
        self.config = config
        self.simulation = simulation
        self.tissue = tissue
        rng = np.random.default_rng(seed)
        self.kinematics = Kinematics(config)
        self.axes = ServoAxes(config.actuator, simulation.mechanics)
        self._mechanism = TipMechanism(
            config, simulation.mechanics, self.kinematics, np.random.default_rng(rng.integers(2**63))
        )
        self._drag = TissueDrag(simulation.tissue)
        self._stage = StageMotion(simulation.tissue, np.random.default_rng(rng.integers(2**63)))
        self._dt_s = 1.0 / (physics_hz or config.rates.daq_hz)
        self.t_s = 0.0
        self.tip_um = self._mechanism.tip_um(self.axes.angle_deg)
        self._drag.reset_contact(self.tip_um)
        history_len = int(self.HISTORY_S / self._dt_s) + 2
        self._history: deque[tuple[float, float, float]] = deque(maxlen=history_len)
        self._record()
        self.laser_shots: list[LaserShot] = []
        self.probe_lifted = False
        self.lock = threading.RLock()
        self.step_listeners: list[Callable[[float], None]] = []
        """Called with the world's time after every physics step (under the lock): the simulated devices that keep
        their own time (the motor controllers' status periods) follow the world's clock through it."""

    @property
    def tissue_displacement_um(self) -> np.ndarray:
        """Where the tissue's material origin is now, relative to where it was at rest (drive frame)."""
        return self._drag.displacement_um + self._stage.displacement_um

    @property
    def probe_on_tissue_um(self) -> np.ndarray:
        """The probe centre in the tissue's material frame: what the camera sees."""
        return self.tip_um - self.tissue_displacement_um

    def _record(self) -> None:
        rel = self.probe_on_tissue_um
        self._history.append((self.t_s, float(rel[0]), float(rel[1])))

    def step_to(self, t_s: float) -> None:
        """Integrate the physics up to t_s (no-op if t_s is not ahead); devices on several threads may call it."""
        with self.lock:
            self._step_to(t_s)

    def _step_to(self, t_s: float) -> None:
        while self.t_s + self._dt_s <= t_s + 1e-12:
            self.axes.step(self._dt_s)
            self.tip_um = self._mechanism.tip_um(self.axes.angle_deg)
            self._drag.step(self.tip_um, self._dt_s)
            self._stage.step(self._dt_s)
            self.t_s += self._dt_s
            self._record()
            for listener in self.step_listeners:
                listener(self.t_s)

    def probe_on_tissue_at(self, t_s: float) -> np.ndarray:
        """The probe's tissue-frame position at a recent time (linear interpolation in the physics history)."""
        with self.lock:
            history = list(self._history)
        times = [entry[0] for entry in history]
        if t_s >= times[-1]:
            return np.array(history[-1][1:])
        if t_s <= times[0]:
            return np.array(history[0][1:])
        index = int(np.searchsorted(times, t_s))
        t0, x0, y0 = history[index - 1]
        t1, x1, y1 = history[index]
        w = (t_s - t0) / (t1 - t0) if t1 > t0 else 0.0
        return np.array([x0 + w * (x1 - x0), y0 + w * (y1 - y0)])

    def fire_laser(self, t_s: float) -> LaserShot:
        """Deliver one pulse where the laser fibre points now and mark the tissue there."""
        with self.lock:
            return self._fire_laser(t_s)

    def _fire_laser(self, t_s: float) -> LaserShot:
        self._step_to(t_s)
        laser = self.config.laser
        spot_drive = self.tip_um + np.array([laser.offset_x_um, laser.offset_y_um])
        spot_tissue = spot_drive - self.tissue_displacement_um
        self.tissue.mark_ablation(
            float(spot_tissue[0]), float(spot_tissue[1]), laser.spot_diameter_um, laser.thermal_spread_um
        )
        shot = LaserShot(
            t_s, (float(spot_drive[0]), float(spot_drive[1])), (float(spot_tissue[0]), float(spot_tissue[1]))
        )
        self.laser_shots.append(shot)
        return shot

    def settle(self, duration_s: float) -> None:
        """Let the mechanism come to rest and the tissue relax to the probe's present contact point."""
        with self.lock:
            self._step_to(self.t_s + duration_s)
            self._drag.reset_contact(self.tip_um)

    def set_stage_running(self, running: bool) -> None:
        with self.lock:
            self._stage.running = running

    def set_probe_lifted(self, lifted: bool) -> None:
        """The operator lifts the probe off the tissue (the camera then sees only the bundle) or puts it back."""
        with self.lock:
            self.probe_lifted = lifted
            if not lifted:
                self._drag.reset_contact(self.tip_um)


class SimTruth:
    """The explicit ground-truth handle: what really happened, for tests and metrics only (never the engine)."""

    def __init__(self, world: SimWorld) -> None:
        self._world = world

    @property
    def t_s(self) -> float:
        return self._world.t_s

    @property
    def tip_um(self) -> np.ndarray:
        return self._world.tip_um.copy()

    @property
    def tissue_displacement_um(self) -> np.ndarray:
        return self._world.tissue_displacement_um.copy()

    @property
    def probe_on_tissue_um(self) -> np.ndarray:
        return self._world.probe_on_tissue_um.copy()

    def probe_on_tissue_at(self, t_s: float) -> np.ndarray:
        return self._world.probe_on_tissue_at(t_s)

    @property
    def phi_rad(self) -> float:
        return math.radians(self._world.simulation.phi_deg)

    @property
    def laser_shots(self) -> list[LaserShot]:
        return list(self._world.laser_shots)


class SimOperator:
    """What the person at the instrument does that no driver commands: lift the probe off the tissue and put it back
    (to capture the darkfield background). Tests and the headless tools act as the operator through this handle."""

    def __init__(self, world: SimWorld) -> None:
        self._world = world

    def lift_probe(self) -> None:
        self._world.set_probe_lifted(True)

    def lower_probe(self) -> None:
        self._world.set_probe_lifted(False)

    def stop_stage(self) -> None:
        """Hold the motorised specimen stage still (while the probe is calibrated)."""
        self._world.set_stage_running(False)

    def start_stage(self) -> None:
        self._world.set_stage_running(True)
