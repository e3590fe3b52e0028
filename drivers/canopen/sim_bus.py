"""The simulated instrument's motor controllers, reached through CANopen exactly as the real ones are.

SimCanopenMotors puts two FaulhaberControllerSim (config.can.node_ids) and the real master (FaulhaberMotors) on a
python-can virtual channel unique to the instance, so that several instruments or tests in one process never hear
each other. The interface is always `virtual` here, whatever config.can.interface names for the real instrument.

Coupling with drivers.sim.world: the analog set-values still come from the simulated DAQ (SimAnalogOut.write_v ->
world.axes.set_volts); the controllers read them from the world's ServoAxes, gate its motion on Operation Enabled
(ServoAxesDrive sets ServoAxes.enabled, so the world does not move before power_on()) and report its position. The
world steps ServoAxes on the engine's clock while CAN runs in real time, so this pairs with the real clock: under a
virtual clock running faster than real time the readback would lag the world by many control periods.

Use from drivers/sim/instrument.py:
    motors = SimCanopenMotors(world.axes, config, on_fault=handler)
    motors.start()              # controllers power up; the master brings them up (power stages off)
    motors.master.power_on()    # the axes now follow the DAQ
    ... motors.measured_deg() ... motors.close()
"""

from __future__ import annotations

import uuid
from pathlib import Path

from drivers.canopen.faulhaber_master import FaultHandler, FaulhaberMotors
from drivers.canopen.faulhaber_sim import FaulhaberControllerSim
from drivers.canopen.servo_channel import ServoAxesDrive
from drivers.sim.mechanics import ServoAxes
from engine.config import InstrumentConfig


class SimCanopenMotors:
    """drivers.interfaces.MotorAxes of the simulated instrument, read back over a simulated CANopen bus."""

    def __init__(self, axes: ServoAxes, config: InstrumentConfig, on_fault: FaultHandler | None = None,
                 log_file: Path | str | None = None) -> None:
        # Prefixed, so that a configured name like "can0" still gives the logs their channel number.
        channel = f"sim-{uuid.uuid4().hex[:12]}-{config.can.channel}"
        can_config = config.can.model_copy(update={"interface": "virtual", "channel": channel})
        self.config = config.model_copy(update={"can": can_config})
        drive = ServoAxesDrive(axes, config.actuator)
        self.controllers = tuple(
            FaulhaberControllerSim(node_id, drive.channel(axis), channel=channel, bitrate=can_config.bitrate,
                                   tick_hz=config.rates.can_status_hz)
            for axis, node_id in enumerate(can_config.node_ids))
        self.master = FaulhaberMotors(self.config, on_fault=on_fault, log_file=log_file)

    def start(self) -> None:
        """Switch the controllers on and bring them up from the master."""
        try:
            for controller in self.controllers:
                controller.start()
            self.master.start()
        except BaseException:
            self.close()
            raise

    def measured_deg(self) -> tuple[float, float]:
        return self.master.measured_deg()

    def close(self) -> None:
        self.master.close()
        for controller in self.controllers:
            controller.close()

    def __enter__(self) -> SimCanopenMotors:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
