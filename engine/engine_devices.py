"""The devices the engine drives, through their interfaces only: what the composition root hands the engine."""

from __future__ import annotations

from dataclasses import dataclass

from engine.ports import AnalogOut, Camera, Laser, MotorAxes


@dataclass
class EngineDevices:
    """The devices the engine drives. The engine's parts read a device from here each time they use it, so a device
    replaced here (a test's recording or failing wrapper) is the one used from then on."""

    analog_out: AnalogOut
    camera: Camera
    motors: MotorAxes
    laser: Laser
