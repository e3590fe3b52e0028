"""The FAULHABER command channel of the CF controllers, and the analog positioning it configures.

A request travels in RxPDO2: the command code (0x2301:01) and a signed 32-bit argument (0x2301:02). The controller
answers in TxPDO2 with the same code (0x2302:01), a signed 32-bit value (0x2302:02) and a status byte (0x2302:03,
1 = executed). The code is repeated in the answer so that answers to the 200 Hz position queries and to the
occasional configuration command can share the channel.

FaulhaberCommand is the subset endoscan uses. Check the codes against the command table of the installed firmware's
manual before the first run on a new controller model: a controller answers a code it does not know with
UNKNOWN_COMMAND, which the master turns into a bring-up error naming the command, so a wrong table stops bring-up
instead of configuring the drive silently wrong.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, IntFlag

from engine.config import ActuatorConfig

#: The analog input's full scale: +ANALOG_FULL_SCALE_V maps to the upper LL limit, -ANALOG_FULL_SCALE_V to the lower.
ANALOG_FULL_SCALE_V = 10.0


class FaulhaberCommand(IntEnum):
    DI = 0x08  # disable the drive: power stage off
    EN = 0x0F  # enable the drive
    SOR = 0x8E  # set-value source, argument a SetValueSource
    APCMOD = 0x02  # analog positioning: the analog input sets a target position within the LL range
    CONTMOD = 0x06  # leave analog positioning (continuous, digitally commanded mode)
    LL = 0xB5  # position range limit: positive argument sets the upper limit, negative the lower
    HO = 0xB8  # home: the actual position becomes the argument (0 = here is the centre)
    POS = 0x40  # query: actual position, increments
    GN = 0x43  # query: actual velocity, motor rpm
    GST = 0x46  # query: DriveStatus bits


class SetValueSource(IntEnum):
    DIGITAL = 0  # set-values by CAN / RS232 commands
    ANALOG = 1  # set-value from the analog input voltage
    PWM = 2  # set-value from a PWM signal on the analog input


class CommandStatus(IntEnum):
    OK = 1
    INVALID_PARAMETER = -5
    UNKNOWN_COMMAND = -7
    NOT_AVAILABLE = -8  # known, but not possible in the drive's present state


class DriveStatus(IntFlag):
    """Bits of the GST answer."""

    POWER_STAGE_ON = 0x01
    ANALOG_POSITIONING = 0x02
    ANALOG_SET_VALUE = 0x04
    FAULT = 0x08
    TARGET_REACHED = 0x10


@dataclass(frozen=True, slots=True)
class CommandResult:
    """One TxPDO2 answer."""

    command: int
    value: int
    status: int

    @property
    def ok(self) -> bool:
        return self.status == CommandStatus.OK

    def describe_status(self) -> str:
        try:
            return CommandStatus(self.status).name
        except ValueError:
            return f"status {self.status}"


def command_name(code: int) -> str:
    try:
        return FaulhaberCommand(code).name
    except ValueError:
        return f"command 0x{code:02X}"


def analog_limit_increments(actuator: ActuatorConfig) -> int:
    """The LL range (symmetric) that gives the instrument's analog scale: increments_range over voltage_range_v.

    The controller maps its fixed +-ANALOG_FULL_SCALE_V onto +-LL, so LL = increments per volt x full scale
    (50 000 increments for the paper's 100 000 increments over 20 V).
    """
    return round(actuator.increments_range / actuator.voltage_range_v * ANALOG_FULL_SCALE_V)
