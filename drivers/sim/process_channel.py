"""The simulated controllers' view of the axes of the simulated hardware process (live runs on the real clock).

python-can's `virtual` bus reaches only the process it was opened in, so on a live run the whole CANopen pair (the
master and both simulated controllers) stays in the engine's process while the physics runs in the child of
drivers.sim.hardware_process. Each controller reads what it needs from the child's shared memory, as a real
controller reads its analog input and hall sensors:
  - the analog input is the newest set-value the DAQ proxy wrote into the set-value ring (ProcessAnalogOut);
  - the position is the encoder angle the child publishes every physics step (ProcessMotorAxes);
  - the velocity (GN, 0x606C) is the mean since the previous velocity query, from those angles: the child publishes
    no velocity of its own, and only diagnostics ask for it.
Switching a power stage sends ("motors_powered", both) to the child, which then lets its axes move or holds them,
as ServoAxesDrive gates the in-process world: the axes move only while both controllers drive them.

The CAN traffic then shares the engine's interpreter with the control loop, as the master alone does on the real
instrument; the extra cost is the two simulated controllers' receive and timer threads.
"""

from __future__ import annotations

import threading
import time

from drivers.sim.hardware_layout import SETPOINT_SLOTS
from drivers.sim.hardware_process import ProcessMotorAxes, SimHardwareProcess
from engine.config import ActuatorConfig

MOTORS_POWERED_COMMAND = "motors_powered"
"""The command (with one bool) that tells the simulated hardware process whether its axes are driven."""


class ProcessAxesDrive:
    """Both controllers' access to the axes of a SimHardwareProcess; the axes are held until both are powered."""

    def __init__(self, hardware: SimHardwareProcess, actuator: ActuatorConfig) -> None:
        self._hardware = hardware
        self._encoders = ProcessMotorAxes(hardware)
        self._deg_per_v = actuator.deg_per_v
        self._increments_per_deg = actuator.increments_per_rev * actuator.gear_ratio / 360.0
        self._motor_rpm_per_deg_s = actuator.gear_ratio / 360.0 * 60.0
        self._powered = [False, False]
        self._lock = threading.Lock()
        hardware.commands.put((MOTORS_POWERED_COMMAND, False))

    def channel(self, axis: int) -> ProcessAxisChannel:
        if axis not in (0, 1):
            raise ValueError(f"axis must be 0 (x) or 1 (y), not {axis}")
        return ProcessAxisChannel(self, axis)

    @property
    def increments_per_v(self) -> float:
        return self._deg_per_v * self._increments_per_deg

    def analog_input_v(self, axis: int) -> float:
        ring = self._hardware.setpoint
        written = int(ring[SETPOINT_SLOTS, 0])
        if written == 0:
            return 0.0
        # Rows are [t, v1, v2]; a row is complete before the count that includes it is published.
        return float(ring[(written - 1) % SETPOINT_SLOTS, 1 + axis])

    def angle_deg(self, axis: int) -> float:
        return self._encoders.measured_deg()[axis]

    def position_increments(self, axis: int) -> int:
        return round(self.angle_deg(axis) * self._increments_per_deg)

    def motor_rpm(self, deg_s: float) -> float:
        return deg_s * self._motor_rpm_per_deg_s

    def set_powered(self, axis: int, powered: bool) -> None:
        with self._lock:
            before = all(self._powered)
            self._powered[axis] = powered
            after = all(self._powered)
            if after != before:
                self._hardware.commands.put((MOTORS_POWERED_COMMAND, after))


class ProcessAxisChannel:
    """One axis of a ProcessAxesDrive, in the controller's units (drivers.sim.canopen.motor_channel.MotorChannel)."""

    def __init__(self, drive: ProcessAxesDrive, axis: int) -> None:
        self._drive = drive
        self.axis = axis
        self._last_velocity_query: tuple[float, float] | None = None

    @property
    def increments_per_v(self) -> float:
        return self._drive.increments_per_v

    def analog_input_v(self) -> float:
        return self._drive.analog_input_v(self.axis)

    def position_increments(self) -> int:
        return self._drive.position_increments(self.axis)

    def velocity_rpm(self) -> float:
        now_s, angle_deg = time.monotonic(), self._drive.angle_deg(self.axis)
        last, self._last_velocity_query = self._last_velocity_query, (now_s, angle_deg)
        if last is None or now_s <= last[0]:
            return 0.0
        return self._drive.motor_rpm((angle_deg - last[1]) / (now_s - last[0]))

    def set_powered(self, powered: bool) -> None:
        self._drive.set_powered(self.axis, powered)
