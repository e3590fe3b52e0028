"""The FAULHABER command channel of the CF controllers, and the analog positioning it configures.

A request travels in RxPDO2: the command code (0x2301:01, U8) and a signed 32-bit argument (0x2301:02). The
controller answers in TxPDO2 with the command echoed (0x2301:01, U8), its result (0x2302:01, I32) and an error code
(0x2302:02, I8; 1 = executed). The code is echoed so that answers to the 200 Hz position queries and to the
occasional configuration command can share the channel. These objects are the EDS's (drivers/canopen/eds), and the
master checks the controller's fixed maps against it.

FaulhaberCommand is the subset endoscan uses. The codes, and where each comes from (a wrong code on hardware runs
another command, e.g. 0x46 is STEPMOD, not a status query):
  - GN 0x2B, OST 0x57, CST 0x58: the command table used on the instrument's controllers (issue 13), which also
    corrected GN (was 0x43) and the status query (was "GST" 0x46, which is STEPMOD).
  - DI 0x08, EN 0x0F, SOR 0x8E, APCMOD 0x02, CONTMOD 0x06, LL 0xB5, HO 0xB8, POS 0x40: endoscan's earlier table,
    not confirmed against a document: the public corpus searched for issue 13 holds the "Communication / Function
    Manual, Motion Control Series MCBL 300x CF with FAULHABER CAN" (4th ed., 2014) by title only, not its command
    table. Check them against that table before the first run on hardware.
A controller answers a code it does not know with UNKNOWN_COMMAND, and the master checks the echoed code of every
answer, so a code the firmware lacks stops bring-up naming the command.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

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
    GN = 0x2B  # query: actual velocity, motor rpm
    OST = 0x57  # query: operation status (the controller's error and operating flags)
    CST = 0x58  # query: configuration status (the modes the controller is configured in)


class SetValueSource(IntEnum):
    DIGITAL = 0  # set-values by CAN / RS232 commands
    ANALOG = 1  # set-value from the analog input voltage
    PWM = 2  # set-value from a PWM signal on the analog input


class CommandStatus(IntEnum):
    OK = 1
    INVALID_PARAMETER = -5
    UNKNOWN_COMMAND = -7
    NOT_AVAILABLE = -8  # known, but not possible in the drive's present state


@dataclass(frozen=True, slots=True)
class CommandResult:
    """One TxPDO2 answer: the command echoed, its result and the error code (status)."""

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
