"""Assembly of the simulated instrument from the configuration: in the engine's process on a virtual clock (tests,
headless runs faster than real time), or as separate hardware in its own process on the real clock (live)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from drivers.sim.camera_render import BundleCameraRenderer
from drivers.sim.devices import SimAnalogOut, SimCamera, SimLaser, SimMotorAxes
from drivers.sim.tissue import make_phantom
from drivers.sim.world import SimOperator, SimTruth, SimWorld
from engine.clock import RealClock
from engine.config import InstrumentConfig


@dataclass
class SimInstrument:
    """The simulated devices the engine may use, and the ground-truth handle (truth) and operator it must not.

    world is the in-process physics (None when the instrument runs as a separate process).
    """

    analog_out: Any
    motors: Any
    camera: Any
    laser: Any
    truth: Any
    operator: Any
    world: SimWorld | None = None
    hardware: Any = None

    def close(self) -> None:
        if self.hardware is not None:
            self.hardware.close()


def build_sim_instrument(config: InstrumentConfig, seed: int | None = None) -> SimInstrument:
    """Build the simulated instrument; seed defaults to the configuration's, so runs are reproducible."""
    sim = config.simulation
    run_seed = sim.seed if seed is None else seed
    tissue = make_phantom(sim.tissue.phantom, seed=run_seed, image_um_per_px=sim.tissue.image_um_per_px)
    world = SimWorld(config, tissue, seed=run_seed)
    probe = config.active_probe
    renderer = BundleCameraRenderer(probe, sim, seed=run_seed + 1)
    camera = SimCamera(world, renderer, fps=probe.fps, um_per_px=probe.um_per_camera_px)
    return SimInstrument(
        analog_out=SimAnalogOut(world), motors=SimMotorAxes(world), camera=camera, laser=SimLaser(world),
        truth=SimTruth(world), operator=SimOperator(world), world=world,
    )


def start_sim_hardware(config: InstrumentConfig, clock: RealClock, seed: int | None = None) -> SimInstrument:
    """The simulated instrument as separate hardware (drivers.sim.hardware_process), on the engine's real clock."""
    from drivers.sim.hardware_process import (ProcessAnalogOut, ProcessCamera, ProcessLaser, ProcessMotorAxes,
                                              ProcessOperator, ProcessTruth, SimHardwareProcess)

    hardware = SimHardwareProcess(config, clock, seed)
    probe = config.active_probe
    return SimInstrument(
        analog_out=ProcessAnalogOut(hardware, config.actuator.v_limit_v), motors=ProcessMotorAxes(hardware),
        camera=ProcessCamera(hardware, probe.fps, probe.um_per_camera_px), laser=ProcessLaser(hardware),
        truth=ProcessTruth(hardware), operator=ProcessOperator(hardware), hardware=hardware,
    )
