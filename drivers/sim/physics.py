"""The simulated instrument's physics and the devices that sit on it, without the motor controllers.

Both ways of running the simulator build this: in the engine's process on a virtual clock (drivers.sim.instrument,
which adds the simulated CANopen controllers), and in the simulated hardware's own process (drivers.sim.hardware_main,
whose controllers stay in the engine's process).
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.sim.camera_render import BundleCameraRenderer
from drivers.sim.config import SimulationConfig
from drivers.sim.devices import SimAnalogOut, SimCamera, SimLaser
from drivers.sim.tissue import make_phantom
from drivers.sim.world import SimOperator, SimTruth, SimWorld
from engine.config import InstrumentConfig


@dataclass
class SimPhysics:
    """The simulated world and its devices: the DAQ's outputs, the camera and the laser, the ground truth (tests and
    tools only) and the operator's hands."""

    world: SimWorld
    analog_out: SimAnalogOut
    camera: SimCamera
    laser: SimLaser
    truth: SimTruth
    operator: SimOperator


def build_sim_physics(config: InstrumentConfig, simulation: SimulationConfig, seed: int | None = None) -> SimPhysics:
    """The simulated world on its phantom, with its camera; seed defaults to the simulation's, so runs repeat."""
    run_seed = simulation.seed if seed is None else seed
    tissue = make_phantom(simulation.tissue.phantom, seed=run_seed, image_um_per_px=simulation.tissue.image_um_per_px)
    world = SimWorld(config, simulation, tissue, seed=run_seed)
    probe = config.active_probe
    renderer = BundleCameraRenderer(probe, simulation, seed=run_seed + 1)
    camera = SimCamera(world, renderer, fps=probe.fps, um_per_px=probe.um_per_camera_px)
    return SimPhysics(
        world=world,
        analog_out=SimAnalogOut(world),
        camera=camera,
        laser=SimLaser(world),
        truth=SimTruth(world),
        operator=SimOperator(world),
    )
