"""The simulated controllers' view of the axes of the in-process simulated world.

A simulated controller sees its motor through a MotorChannel (drivers.sim.canopen.motor_channel): the analog input
voltage, the encoder and the power stage; FaulhaberControllerSim takes one per controller from an AxesDrive.
ServoAxesDrive is the drive of the in-process simulated world; drivers.sim.process_channel has the one for the
simulated hardware in its own process.

The simulated world integrates both servo axes in one drivers.sim.mechanics.ServoAxes, fed by the DAQ's analog
outputs. ServoAxesDrive splits it into the two controllers' views without changing it. ServoAxes has one `enabled`
flag for both axes, so the simulated motors move only while both controllers drive them: one controller leaving
Operation Enabled (power off, quick stop, fault, lost node) stops both axes. That is the conservative reading of the
pair: the engine treats either controller's loss of drive as a fault of the mechanism anyway. An axis that is not
driven holds its position in the simulation (velocity zero, angle frozen) and ignores its analog input.

Thread-safety: the world steps ServoAxes on the engine's thread while the controllers read it on CAN threads. They
only read single float elements and assign the boolean `enabled`, each atomic under the GIL, so no lock is shared.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

from drivers.sim.mechanics import ServoAxes
from engine.config import ActuatorConfig


@dataclass(frozen=True, slots=True)
class _AxisScales:
    deg_per_v: float
    increments_per_deg: float
    motor_rpm_per_deg_s: float


class ServoAxesDrive:
    """Both controllers' access to one ServoAxes; motion is gated until both power stages are on."""

    def __init__(self, axes: ServoAxes, actuator: ActuatorConfig) -> None:
        self._axes = axes
        self._scales = _AxisScales(
            deg_per_v=actuator.deg_per_v,
            increments_per_deg=actuator.increments_per_rev * actuator.gear_ratio / 360.0,
            motor_rpm_per_deg_s=actuator.gear_ratio / 360.0 * 60.0,
        )
        self._powered = [False, False]
        self._lock = threading.Lock()
        axes.enabled = False

    def channel(self, axis: int) -> ServoAxisChannel:
        if axis not in (0, 1):
            raise ValueError(f"axis must be 0 (x) or 1 (y), not {axis}")
        return ServoAxisChannel(self._axes, axis, self._scales, self._set_powered)

    def _set_powered(self, axis: int, powered: bool) -> None:
        with self._lock:
            self._powered[axis] = powered
            self._axes.enabled = all(self._powered)


class ServoAxisChannel:
    """One axis of a ServoAxesDrive, in the controller's units (volts in, increments and motor rpm out)."""

    def __init__(self, axes: ServoAxes, axis: int, scales: _AxisScales, power: Callable[[int, bool], None]) -> None:
        self._axes = axes
        self._scales = scales
        self._power = power
        self.axis = axis

    @property
    def increments_per_v(self) -> float:
        """The mechanics' analog scale, for checking the controller's LL range against it."""
        return self._scales.deg_per_v * self._scales.increments_per_deg

    def analog_input_v(self) -> float:
        """The voltage the DAQ holds on this controller's analog input."""
        return float(self._axes.command_deg[self.axis]) / self._scales.deg_per_v

    def position_increments(self) -> int:
        """Hall-sensor position of the motor, whole increments from the mechanical centre."""
        return round(float(self._axes.angle_deg[self.axis]) * self._scales.increments_per_deg)

    def velocity_rpm(self) -> float:
        return float(self._axes.velocity_deg_s[self.axis]) * self._scales.motor_rpm_per_deg_s

    def set_powered(self, powered: bool) -> None:
        self._power(self.axis, powered)
