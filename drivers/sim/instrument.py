"""Assembly of the simulated instrument from the configuration: in the engine's process on a virtual clock (tests,
headless runs faster than real time), or as separate hardware in its own process on the real clock (live).

Either way the motors are reached as on the real instrument: the CANopen master (drivers.canopen.faulhaber_master)
brings two simulated Faulhaber controllers up on a python-can virtual bus (drivers.sim.canopen.sim_bus), and the
axes move only while the controllers drive them.
  - In process: the controllers and the master keep no time of their own; they are stepped by the simulated world
    at each CAN status period of its time, and the master judges ages on the world's clock, so a VirtualClock run
    is deterministic however fast or slow it runs against the wall clock.
  - Separate hardware: the virtual bus is in-process only, so the whole CAN pair stays in the engine's process,
    stepped by one thread at each status period of the engine's RealClock, and the controllers read the child's
    set-values and encoders from its shared memory and switch its axes through its command queue
    (drivers.sim.process_channel, drivers.sim.canopen.sim_bus for why one stepping thread).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from drivers.canopen.config import CanConfig
from drivers.sim.canopen.sim_bus import SimCanopenMotors
from drivers.sim.config import SimulationConfig
from drivers.sim.hardware_process import (
    ProcessAnalogOut,
    ProcessCamera,
    ProcessLaser,
    ProcessOperator,
    ProcessTruth,
    SimHardwareProcess,
)
from drivers.sim.physics import SimPhysics, build_sim_physics
from drivers.sim.process_channel import ProcessAxesDrive
from drivers.sim.servo_channel import ServoAxesDrive
from drivers.sim.world import LaserShot, SimWorld
from engine.clock import RealClock
from engine.config import InstrumentConfig
from engine.ports import AnalogOut, Camera, Laser


class SimulatedLaser(Laser, Protocol):
    """The simulated laser: a Laser that also counts the pulses it delivered (ground truth for tests and tools)."""

    @property
    def pulses_delivered(self) -> int: ...


class GroundTruth(Protocol):
    """What really happened on the simulated tissue: for tests, metrics and recording tools, never the engine."""

    @property
    def probe_on_tissue_um(self) -> np.ndarray:
        """The probe centre in the tissue's material frame now (drive-frame axes, um)."""
        ...

    def probe_on_tissue_at(self, t_s: float) -> np.ndarray:
        """The same at a recent time t_s."""
        ...

    @property
    def laser_shots(self) -> list[LaserShot]: ...


class SimOperatorHands(Protocol):
    """What the person at the instrument does that no driver commands (see drivers.sim.world.SimOperator)."""

    def lift_probe(self) -> None: ...

    def lower_probe(self) -> None: ...

    def stop_stage(self) -> None: ...

    def start_stage(self) -> None: ...


@dataclass
class SimInstrument:
    """The simulated devices the engine may use (the ports), and the ground-truth handle (truth) and operator it
    must not.

    physics is the in-process world and its devices (None when the instrument runs as separate hardware, then
    hardware is the handle of its process).
    """

    analog_out: AnalogOut
    motors: SimCanopenMotors
    camera: Camera
    laser: SimulatedLaser
    truth: GroundTruth
    operator: SimOperatorHands
    physics: SimPhysics | None = None
    hardware: SimHardwareProcess | None = None

    @property
    def world(self) -> SimWorld | None:
        """The in-process simulated world, None when the instrument runs as separate hardware."""
        return None if self.physics is None else self.physics.world

    def close(self) -> None:
        """Take the controllers off the bus (their power stages off), then stop the separate hardware."""
        self.motors.close()
        if self.hardware is not None:
            self.hardware.close()


class WorldClock:
    """The simulated world's time as a clock: the instrument's time as the simulated hardware keeps it."""

    def __init__(self, world: SimWorld) -> None:
        self._world = world

    def now_s(self) -> float:
        return self._world.t_s


def build_sim_instrument(
    config: InstrumentConfig, simulation: SimulationConfig, can: CanConfig, seed: int | None = None
) -> SimInstrument:
    """Build the simulated instrument in this process; seed defaults to the simulation's, so runs are reproducible.

    The motor controllers (node ids and timing from can, always on a virtual bus) are brought up (power stages off)
    before this returns.
    """
    physics = build_sim_physics(config, simulation, seed)
    world = physics.world
    motors = SimCanopenMotors(
        ServoAxesDrive(world.axes, config.actuator), config, can, clock=WorldClock(world), stepped=True
    )
    world.step_listeners.append(motors.on_time)
    motors.start()
    return SimInstrument(
        analog_out=physics.analog_out,
        motors=motors,
        camera=physics.camera,
        laser=physics.laser,
        truth=physics.truth,
        operator=physics.operator,
        physics=physics,
    )


def start_sim_hardware(
    config: InstrumentConfig, simulation: SimulationConfig, can: CanConfig, clock: RealClock, seed: int | None = None
) -> SimInstrument:
    """The simulated instrument as separate hardware (drivers.sim.hardware_process), on the engine's real clock,
    with its motor controllers brought up (power stages off) in this process."""
    hardware = SimHardwareProcess(config, simulation, clock, seed)
    try:
        motors = SimCanopenMotors(ProcessAxesDrive(hardware, config.actuator), config, can, clock=clock, stepped=True)
        motors.start()
        motors.start_stepping()
    except BaseException:
        hardware.close()
        raise
    probe = config.active_probe
    return SimInstrument(
        analog_out=ProcessAnalogOut(hardware, config.actuator.v_limit_v),
        motors=motors,
        camera=ProcessCamera(hardware, probe.fps, probe.um_per_camera_px),
        laser=ProcessLaser(hardware, config.laser),
        truth=ProcessTruth(hardware),
        operator=ProcessOperator(hardware),
        hardware=hardware,
    )
