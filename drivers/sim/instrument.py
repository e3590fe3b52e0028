"""Assembly of the simulated instrument from the configuration: in the engine's process on a virtual clock (tests,
headless runs faster than real time), or as separate hardware in its own process on the real clock (live).

Either way the motors are reached as on the real instrument: the CANopen master (drivers.canopen.faulhaber_master)
brings two simulated Faulhaber controllers up on a python-can virtual bus (drivers.canopen.sim_bus), and the axes
move only while the controllers drive them.
  - In process: the controllers and the master keep no time of their own; they are stepped by the simulated world
    at each CAN status period of its time, and the master judges ages on the world's clock, so a VirtualClock run
    is deterministic however fast or slow it runs against the wall clock.
  - Separate hardware: the virtual bus is in-process only, so the whole CAN pair stays in the engine's process,
    stepped by one thread at each status period of the engine's RealClock, and the controllers read the child's
    set-values and encoders from its shared memory and switch its axes through its command queue
    (drivers.canopen.process_channel, drivers.canopen.sim_bus for why one stepping thread).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from drivers.canopen.servo_channel import ServoAxesDrive
from drivers.canopen.sim_bus import SimCanopenMotors
from drivers.sim.camera_render import BundleCameraRenderer
from drivers.sim.devices import SimAnalogOut, SimCamera, SimLaser
from drivers.sim.tissue import make_phantom
from drivers.sim.world import SimOperator, SimTruth, SimWorld
from engine.clock import RealClock
from engine.config import InstrumentConfig


@dataclass
class SimInstrument:
    """The simulated devices the engine may use, and the ground-truth handle (truth) and operator it must not.

    world is the in-process physics (None when the instrument runs as a separate process). motors is None only for
    the physics of the separate hardware process, whose motor controllers are in the engine's process.
    """

    analog_out: Any
    motors: SimCanopenMotors | None
    camera: Any
    laser: Any
    truth: Any
    operator: Any
    world: SimWorld | None = None
    hardware: Any = None

    def close(self) -> None:
        """Take the controllers off the bus (their power stages off), then stop the separate hardware."""
        if self.motors is not None:
            self.motors.close()
        if self.hardware is not None:
            self.hardware.close()


class WorldClock:
    """The simulated world's time as a clock: the instrument's time as the simulated hardware keeps it."""

    def __init__(self, world: SimWorld) -> None:
        self._world = world

    def now_s(self) -> float:
        return self._world.t_s


def build_sim_instrument(config: InstrumentConfig, seed: int | None = None,
                         motor_controllers: bool = True) -> SimInstrument:
    """Build the simulated instrument; seed defaults to the configuration's, so runs are reproducible.

    The motor controllers are brought up (power stages off) before this returns. motor_controllers=False builds
    the bare physics for drivers.sim.hardware_process, whose axes are driven from the engine's process.
    """
    sim = config.simulation
    run_seed = sim.seed if seed is None else seed
    tissue = make_phantom(sim.tissue.phantom, seed=run_seed, image_um_per_px=sim.tissue.image_um_per_px)
    world = SimWorld(config, tissue, seed=run_seed)
    probe = config.active_probe
    renderer = BundleCameraRenderer(probe, sim, seed=run_seed + 1)
    camera = SimCamera(world, renderer, fps=probe.fps, um_per_px=probe.um_per_camera_px)
    motors = None
    if motor_controllers:
        motors = SimCanopenMotors(ServoAxesDrive(world.axes, config.actuator), config, clock=WorldClock(world),
                                  stepped=True)
        world.step_listeners.append(motors.on_time)
        motors.start()
    return SimInstrument(
        analog_out=SimAnalogOut(world), motors=motors, camera=camera, laser=SimLaser(world),
        truth=SimTruth(world), operator=SimOperator(world), world=world,
    )


def start_sim_hardware(config: InstrumentConfig, clock: RealClock, seed: int | None = None) -> SimInstrument:
    """The simulated instrument as separate hardware (drivers.sim.hardware_process), on the engine's real clock,
    with its motor controllers brought up (power stages off) in this process."""
    from drivers.canopen.process_channel import ProcessAxesDrive
    from drivers.sim.hardware_process import (ProcessAnalogOut, ProcessCamera, ProcessLaser, ProcessOperator,
                                              ProcessTruth, SimHardwareProcess)

    hardware = SimHardwareProcess(config, clock, seed)
    try:
        motors = SimCanopenMotors(ProcessAxesDrive(hardware, config.actuator), config, clock=clock, stepped=True)
        motors.start()
        motors.start_stepping()
    except BaseException:
        hardware.close()
        raise
    probe = config.active_probe
    return SimInstrument(
        analog_out=ProcessAnalogOut(hardware, config.actuator.v_limit_v), motors=motors,
        camera=ProcessCamera(hardware, probe.fps, probe.um_per_camera_px), laser=ProcessLaser(hardware),
        truth=ProcessTruth(hardware), operator=ProcessOperator(hardware), hardware=hardware,
    )
