"""Assembly of the simulated instrument from the configuration."""

from __future__ import annotations

from dataclasses import dataclass

from drivers.sim.camera_render import BundleCameraRenderer
from drivers.sim.devices import SimAnalogOut, SimCamera, SimLaser, SimMotorAxes
from drivers.sim.tissue import make_phantom
from drivers.sim.world import SimOperator, SimTruth, SimWorld
from engine.config import InstrumentConfig


@dataclass
class SimInstrument:
    """The simulated devices the engine may use, and the ground-truth handle it must not."""

    analog_out: SimAnalogOut
    motors: SimMotorAxes
    camera: SimCamera
    laser: SimLaser
    truth: SimTruth
    operator: SimOperator
    world: SimWorld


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
