"""The CAN bus's own error reports as the master receives them: error frames, named by their SocketCAN error class.

canopen drops error frames before its subscribers see them, so the master hangs ErrorFrameListener on the network's
notifier next to canopen's own listener; an error frame is then a fault naming the CAN bus ("CAN bus: error frame
(bus off)").
"""

from __future__ import annotations

from collections.abc import Callable

import can

#: The error classes of a SocketCAN error frame (linux/can/error.h), named in the fault an error frame raises.
ERROR_FRAME_CLASSES = {
    0x001: "transmit timeout",
    0x002: "arbitration lost",
    0x004: "controller problem",
    0x008: "protocol violation",
    0x010: "transceiver status",
    0x020: "no acknowledge",
    0x040: "bus off",
    0x080: "bus error",
    0x100: "controller restarted",
}


class ErrorFrameListener(can.Listener):
    """canopen drops error frames before its subscribers see them, so the bus's error reports are caught here."""

    def __init__(self, on_error_frame: Callable[[can.Message], None]) -> None:
        self._on_error_frame = on_error_frame

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._on_error_frame(msg)


def describe_error_frame(msg: can.Message) -> str:
    """The error classes an error frame reports, by name ("bus off", ...), or its raw id for none known."""
    names = [name for bit, name in ERROR_FRAME_CLASSES.items() if msg.arbitration_id & bit]
    return ", ".join(names) if names else f"error frame 0x{msg.arbitration_id:X}"
