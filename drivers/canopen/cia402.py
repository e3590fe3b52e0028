"""The CiA 402 drive state machine, as both ends of the bus see it.

The master decodes the statusword with the masks of canopen's State402 and commands transitions with its controlword
values. The device side (decode_controlword, device_transition, statusword_for) is what the simulated controller
runs; canopen has no drive-side implementation.
"""

from __future__ import annotations

from enum import Enum

from canopen.profiles.p402 import State402

FAULT_RESET_BIT = 0x0080
VOLTAGE_ENABLED_BIT = 0x0010
REMOTE_BIT = 0x0200
TARGET_REACHED_BIT = 0x0400


class DriveState(str, Enum):
    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


class ControlCommand(Enum):
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    ENABLE_OPERATION = "enable operation"


#: States in which the power stage is energised (statusword bit 4, voltage enabled).
_ENERGISED = frozenset(
    {DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE}
)


def state_from_statusword(statusword: int) -> DriveState:
    """The drive state a statusword reports; ValueError for a bit pattern CiA 402 does not define."""
    for name, (mask, value) in State402.SW_MASK.items():
        if statusword & mask == value:
            return DriveState(name)
    raise ValueError(f"statusword 0x{statusword:04X} encodes no CiA 402 state")


def statusword_for(state: DriveState, target_reached: bool = False) -> int:
    """The statusword a drive in this state sends (remote bit set: the controlword is obeyed)."""
    _, value = State402.SW_MASK[state.value]
    word = value | REMOTE_BIT
    if state in _ENERGISED:
        word |= VOLTAGE_ENABLED_BIT
    if target_reached:
        word |= TARGET_REACHED_BIT
    return word


def decode_controlword(controlword: int) -> ControlCommand:
    """The device-control command in bits 0-3 (CiA 402 table: bit 1 low = disable voltage takes precedence)."""
    if not controlword & 0x2:
        return ControlCommand.DISABLE_VOLTAGE
    if not controlword & 0x4:
        return ControlCommand.QUICK_STOP
    if not controlword & 0x1:
        return ControlCommand.SHUTDOWN
    if not controlword & 0x8:
        return ControlCommand.SWITCH_ON
    return ControlCommand.ENABLE_OPERATION


_TRANSITIONS: dict[tuple[DriveState, ControlCommand], DriveState] = {
    (DriveState.SWITCH_ON_DISABLED, ControlCommand.SHUTDOWN): DriveState.READY_TO_SWITCH_ON,
    (DriveState.READY_TO_SWITCH_ON, ControlCommand.SWITCH_ON): DriveState.SWITCHED_ON,
    (DriveState.READY_TO_SWITCH_ON, ControlCommand.ENABLE_OPERATION): DriveState.OPERATION_ENABLED,
    (DriveState.READY_TO_SWITCH_ON, ControlCommand.DISABLE_VOLTAGE): DriveState.SWITCH_ON_DISABLED,
    (DriveState.READY_TO_SWITCH_ON, ControlCommand.QUICK_STOP): DriveState.SWITCH_ON_DISABLED,
    (DriveState.SWITCHED_ON, ControlCommand.ENABLE_OPERATION): DriveState.OPERATION_ENABLED,
    (DriveState.SWITCHED_ON, ControlCommand.SHUTDOWN): DriveState.READY_TO_SWITCH_ON,
    (DriveState.SWITCHED_ON, ControlCommand.DISABLE_VOLTAGE): DriveState.SWITCH_ON_DISABLED,
    (DriveState.SWITCHED_ON, ControlCommand.QUICK_STOP): DriveState.SWITCH_ON_DISABLED,
    (DriveState.OPERATION_ENABLED, ControlCommand.SWITCH_ON): DriveState.SWITCHED_ON,
    (DriveState.OPERATION_ENABLED, ControlCommand.SHUTDOWN): DriveState.READY_TO_SWITCH_ON,
    (DriveState.OPERATION_ENABLED, ControlCommand.DISABLE_VOLTAGE): DriveState.SWITCH_ON_DISABLED,
    (DriveState.OPERATION_ENABLED, ControlCommand.QUICK_STOP): DriveState.QUICK_STOP_ACTIVE,
    (DriveState.QUICK_STOP_ACTIVE, ControlCommand.ENABLE_OPERATION): DriveState.OPERATION_ENABLED,
    (DriveState.QUICK_STOP_ACTIVE, ControlCommand.DISABLE_VOLTAGE): DriveState.SWITCH_ON_DISABLED,
}


def device_transition(state: DriveState, command: ControlCommand) -> DriveState:
    """The state after a device-control command; commands without a transition from this state leave it."""
    return _TRANSITIONS.get((state, command), state)
