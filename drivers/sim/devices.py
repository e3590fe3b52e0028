"""The simulated devices: the same interfaces as the hardware drivers (engine.ports), backed by SimWorld.

The motors are not here: the simulated instrument reaches them through the CANopen driver and simulated Faulhaber
controllers (drivers.sim.canopen.sim_bus), as the real instrument does.
"""

from __future__ import annotations

import math

from drivers.sim.camera_render import BundleCameraRenderer
from drivers.sim.world import SimWorld
from engine.ports import Frame, LaserHealth


class SimAnalogOut:
    """The DAQ's two analog outputs wired to the simulated controllers' analog set-value inputs."""

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        self._limit_v = world.config.actuator.v_limit_v
        self.last_v: tuple[float, float] = (0.0, 0.0)

    def write_v(self, v1_v: float, v2_v: float, t_s: float) -> None:
        if not (math.isfinite(v1_v) and math.isfinite(v2_v)):
            raise ValueError(f"analog output refused a non-finite voltage ({v1_v}, {v2_v})")
        self._world.step_to(t_s)
        v1 = min(max(v1_v, -self._limit_v), self._limit_v)
        v2 = min(max(v2_v, -self._limit_v), self._limit_v)
        self._world.axes.set_volts(v1, v2)
        self.last_v = (v1, v2)


class SimCamera:
    """The simulated endomicroscope camera: frames at the probe's rate, each exposed over the probe's recent motion.

    Frame k's exposure ends at (k + 1) / fps; its timestamp is the middle of the exposure.
    """

    def __init__(self, world: SimWorld, renderer: BundleCameraRenderer, fps: float, um_per_px: float) -> None:
        self._world = world
        self._renderer = renderer
        self._fps = fps
        self._um_per_px = um_per_px
        self._exposure_s = world.simulation.exposure_s
        self._phi_rad = math.radians(world.simulation.phi_deg)
        self._next_seq = 0
        self._t_origin_s = world.t_s

    @property
    def fps(self) -> float:
        return self._fps

    def restart(self) -> None:
        """Start the frame timing afresh from now (as a camera does when acquisition starts)."""
        self._t_origin_s = self._world.t_s
        self._next_seq = 0

    def _exposure_end_s(self, seq: int) -> float:
        return self._t_origin_s + (seq + 1) / self._fps

    def grab(self, t_s: float) -> Frame | None:
        end_s = self._exposure_end_s(self._next_seq)
        if t_s + 1e-9 < end_s:
            return None
        # A camera that is not read in time drops frames; the next one delivered is the latest complete one.
        while self._exposure_end_s(self._next_seq + 1) <= t_s + 1e-9:
            self._next_seq += 1
        end_s = self._exposure_end_s(self._next_seq)
        self._world.step_to(end_s)
        if self._world.probe_lifted:
            pixels = self._renderer.render_darkfield()
        else:
            start_um = self._world.probe_on_tissue_at(end_s - self._exposure_s)
            end_um = self._world.probe_on_tissue_at(end_s)
            pixels = self._renderer.render(
                self._world.tissue,
                (float(start_um[0]), float(start_um[1])),
                (float(end_um[0]), float(end_um[1])),
                self._phi_rad,
            )
        frame = Frame(
            seq=self._next_seq, t_acq_s=end_s - self._exposure_s / 2.0, pixels=pixels, um_per_px=self._um_per_px
        )
        self._next_seq += 1
        return frame


class SimLaser:
    """The CO2 laser: one super pulse per fire(); the world marks the tissue where the fibre points.

    In process the world steps on the engine's virtual clock, so the pulse is one instant of the world's time and
    no watchdog can expire; shut_off() and rearm() latch and clear as the hardware's do."""

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        self.interlock_closed = True
        self.pulses_delivered = 0
        self.latched_by: str | None = None

    def interlock_ok(self) -> bool:
        return self.interlock_closed

    def fire(self, t_s: float) -> None:
        if self.latched_by is not None:
            raise RuntimeError(f"laser latched off ({self.latched_by}): reset first")
        if not self.interlock_closed:
            raise RuntimeError("laser hardware enable is open: pulse refused")
        pulse_s = self._world.config.laser.pulse_ms / 1000.0
        self._world.fire_laser(t_s + pulse_s / 2.0)
        self.pulses_delivered += 1

    def keep_alive(self, t_s: float) -> LaserHealth:
        return LaserHealth(None, 0)

    def shut_off(self, reason: str) -> None:
        if self.latched_by is None:
            self.latched_by = reason

    def rearm(self) -> None:
        self.latched_by = None
