"""What a simulated controller needs of its motor: the analog input voltage, the encoder and the power stage.

The simulated controllers define this and the simulator implements it, for the in-process world
(drivers.sim.servo_channel) and for the simulated hardware in its own process (drivers.sim.process_channel).
"""

from __future__ import annotations

from typing import Protocol


class MotorChannel(Protocol):
    """One motor as its controller sees it, in the controller's units."""

    @property
    def increments_per_v(self) -> float:
        """The mechanics' analog scale, for checking the controller's LL range against it."""
        ...

    def analog_input_v(self) -> float:
        """The voltage the DAQ holds on this controller's analog input."""
        ...

    def position_increments(self) -> int:
        """Hall-sensor position of the motor, whole increments from the mechanical centre."""
        ...

    def velocity_rpm(self) -> float: ...

    def set_powered(self, powered: bool) -> None:
        """The power stage on (the motor follows its target) or off (the motor is not driven)."""
        ...


class AxesDrive(Protocol):
    """Both motors of the mechanism, one MotorChannel per axis (0 = x, 1 = y)."""

    def channel(self, axis: int) -> MotorChannel: ...
