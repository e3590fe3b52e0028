"""A Faulhaber MCBL 3002 S CF as a generic CANopen device would be built from its EDS: independent evidence for the
master, written for the tests without the simulator's code (drivers.sim.canopen) or the master's tables.

It is a canopen.LocalNode with the dictionary canopen.import_od reads from the EDS, so NMT, the SDO server, EMCY and
the PDOs are the canopen library's generic behaviour; on top of it, from the standards and the controller's facts:
  - NMT (CiA 301): on power-up and on reset the boot-up message (0x700 + id, 0x00), then pre-operational; PDOs only
    when operational. canopen's NmtSlave starts a heartbeat by reading 0x1017, which a CF controller does not have,
    so the boot sequence is this device's own.
  - Node guarding (CiA 301): a remote frame on 0x700 + id is answered with the NMT state and a toggle bit that
    alternates, starting at 0 after each boot.
  - CiA 402 drive state machine, from the standard's controlword commands and statusword patterns; every change of
    the statusword goes out in TxPDO1, as the CF's event-driven TxPDO1 does.
  - 0x6061 follows a write of 0x6060 only after MODE_DISPLAY_LAG_S, as a real controller's may.
  - The FAULHABER command channel: RxPDO2 (command, argument) answered in TxPDO2 (command echoed, result, error
    code 1 = executed) with the positions the EDS maps.
  - An error: EMCY; the drive enters FAULT only if 0x2320:03 (fault switches) is non-zero, else it stays enabled.
  - The motor: in Operation Enabled, FAULHABER mode, analog set-value source and analog positioning, it is at the
    target the analog input voltage sets within the LL range (an ideal axis: the position is the target).
Frames arrive on the peer's own notifier thread; one lock serialises them and the test-facing methods.
"""

from __future__ import annotations

import struct
import threading
from collections.abc import Callable
from pathlib import Path

import can
import canopen
from canopen.nmt import NmtSlave

NMT_STATE_CODES = {"INITIALISING": 0, "STOPPED": 4, "OPERATIONAL": 5, "PRE-OPERATIONAL": 127}
MODE_DISPLAY_LAG_S = 0.05
ANALOG_FULL_SCALE_V = 10.0
EXECUTED = 1
UNKNOWN_COMMAND = -7
NOT_POSSIBLE = -8

# The command codes, from the command table used on the instrument's controllers.
DI, EN, SOR, APCMOD, CONTMOD, LL, HO, POS, GN, OST, CST = (
    0x08,
    0x0F,
    0x8E,
    0x02,
    0x06,
    0xB5,
    0xB8,
    0x40,
    0x2B,
    0x57,
    0x58,
)

# CiA 402 statusword patterns (bits 0-3, 5, 6) and the masks that tell them apart.
STATUSWORDS = {
    "NOT READY TO SWITCH ON": 0x0000,
    "SWITCH ON DISABLED": 0x0040,
    "READY TO SWITCH ON": 0x0021,
    "SWITCHED ON": 0x0023,
    "OPERATION ENABLED": 0x0027,
    "QUICK STOP ACTIVE": 0x0007,
    "FAULT REACTION ACTIVE": 0x000F,
    "FAULT": 0x0008,
}
VOLTAGE_ENABLED = 0x0010
REMOTE = 0x0200


class _Nmt(NmtSlave):
    """canopen's NMT slave state, with this device's boot sequence (no heartbeat object to read)."""

    def __init__(self, peer: CfPeer, node: canopen.LocalNode) -> None:
        super().__init__(node.id, node)
        self._peer = peer

    def on_command(self, can_id: int, data: bytearray, timestamp: float) -> None:
        command, node_id = struct.unpack_from("BB", data)
        if node_id not in (self.id, 0):
            return
        if command in (0x81, 0x82):  # reset node / reset communication
            self._peer.reboot(application=command == 0x81)
        else:
            super().on_command(can_id, data, timestamp)
            self._peer.on_nmt_state()

    def send_command(self, code: int) -> None:
        canopen.nmt.NmtBase.send_command(self, code)


class _GuardRequests(can.Listener):
    def __init__(self, cob_id: int, answer: Callable[[], None]) -> None:
        self._cob_id = cob_id
        self._answer = answer

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_remote_frame and msg.arbitration_id == self._cob_id:
            self._answer()


class CfPeer:
    """One controller on a python-can virtual channel; start() powers it up."""

    def __init__(self, node_id: int, channel: str, eds_path: Path) -> None:
        self.node_id = node_id
        self._channel = channel
        self._lock = threading.RLock()
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.05
        self.network.listeners.append(_GuardRequests(0x700 + node_id, self._answer_guard))
        self.node = canopen.LocalNode(node_id, canopen.import_od(str(eds_path), node_id))
        self.node.nmt = _Nmt(self, self.node)
        self.network.add_node(self.node)
        self.node.add_write_callback(self._on_sdo_write)
        self.node.tpdo.read(from_od=True)
        self.node.rpdo.read(from_od=True)
        self.node.rpdo[1].add_callback(self._on_controlword)
        self.node.rpdo[2].add_callback(self._on_command)
        self.analog_input_v = 0.0
        self.commands: list[tuple[int, int]] = []
        self.repeat_next_toggle = False
        self._reset_application()
        self._toggle = 0

    # ------------------------------------------------------------------------------------------------ test side

    def start(self) -> None:
        self.network.connect(interface="virtual", channel=self._channel)
        self.reboot(application=True)

    def close(self) -> None:
        self.network.disconnect()

    def reboot(self, application: bool = False) -> None:
        """A reset (or power-up): boot-up message, pre-operational; the application state too if application."""
        with self._lock:
            if application:
                self._reset_application()
            self._toggle = 0
            self.node.nmt.send_command(0x82)  # INITIALISING
            self.network.send_message(0x700 + self.node_id, bytes([0]))
            self.node.nmt.send_command(0x80)  # PRE-OPERATIONAL

    def raise_error(self, emcy_code: int) -> None:
        with self._lock:
            self.node.emcy.send(emcy_code, 0x01)
            if self.fault_switches:
                self._set_state("FAULT")

    @property
    def state(self) -> str:
        return self._state

    @property
    def fault_switches(self) -> int:
        return int(self.node.sdo[0x2320][3].raw)

    @property
    def position_increments(self) -> int:
        """The encoder in the homed frame."""
        return self._raw_position() - self._home

    def _raw_position(self) -> int:
        if not self.driven:
            return self._held_raw
        volts = max(-ANALOG_FULL_SCALE_V, min(ANALOG_FULL_SCALE_V, self.analog_input_v))
        limit = self._upper if volts >= 0 else -self._lower
        return round(volts / ANALOG_FULL_SCALE_V * limit)

    @property
    def driven(self) -> bool:
        return self._state == "OPERATION ENABLED" and self._mode == -1 and self._source == 1 and self._analog

    # ------------------------------------------------------------------------------------------------- device

    def _reset_application(self) -> None:
        self._state = "SWITCH ON DISABLED"
        self._last_controlword = 0
        self._mode = -1
        self._source = 0
        self._analog = False
        self._upper, self._lower = 2**31 - 1, -(2**31 - 1)
        self._home = 0
        self._held_raw = 0
        self._published: int | None = None
        for index, subindex in ((0x2320, 3), (0x100C, 0), (0x100D, 0)):
            self.node.data_store.get(index, {}).pop(subindex, None)
        self._store(0x6060, -1)
        self._store(0x6061, -1)
        self._store(0x6041, self._statusword())

    def _store(self, index: int, value: int) -> None:
        """The device's own value of a variable, as an SDO read returns it (without the write callbacks)."""
        od = self.node.object_dictionary[index]
        self.node.data_store.setdefault(index, {})[0] = od.encode_raw(value)

    def on_nmt_state(self) -> None:
        with self._lock:
            if self.node.nmt.state == "OPERATIONAL":
                self._publish(force=True)

    def _answer_guard(self) -> None:
        with self._lock:
            if self.repeat_next_toggle:
                self.repeat_next_toggle = False
                self._toggle ^= 1
            code = NMT_STATE_CODES[self.node.nmt.state] | (self._toggle << 7)
            self._toggle ^= 1
        try:
            self.network.send_message(0x700 + self.node_id, bytes([code]))
        except (can.CanError, RuntimeError):
            pass  # the bus is closing

    def _statusword(self) -> int:
        word = STATUSWORDS[self._state] | REMOTE
        if self._state in ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE"):
            word |= VOLTAGE_ENABLED
        return word

    def _set_state(self, state: str) -> None:
        if self.driven:
            self._held_raw = self._raw_position()
        self._state = state
        self._publish()

    def _publish(self, force: bool = False) -> None:
        word = self._statusword()
        self._store(0x6041, word)
        if self.node.nmt.state != "OPERATIONAL" or (word == self._published and not force):
            return
        self._published = word
        self.node.tpdo[1][0].raw = word
        self.node.tpdo[1].transmit()

    def _on_controlword(self, pdo: canopen.pdo.PdoMap) -> None:
        with self._lock:
            if self.node.nmt.state == "OPERATIONAL":
                self._apply_controlword(int(pdo[0].raw))

    def _apply_controlword(self, word: int) -> None:
        """CiA 402's device control commands and the transitions they trigger from each state."""
        rising_reset = bool(word & 0x80) and not self._last_controlword & 0x80
        self._last_controlword = word
        state = self._state
        if state == "FAULT":
            if rising_reset:
                self._set_state("SWITCH ON DISABLED")
            return
        if word & 0x82 == 0x00:  # disable voltage
            target = "SWITCH ON DISABLED"
        elif word & 0x86 == 0x02:  # quick stop
            target = "QUICK STOP ACTIVE" if state == "OPERATION ENABLED" else "SWITCH ON DISABLED"
            if state == "QUICK STOP ACTIVE":
                target = state
        elif word & 0x87 == 0x06:  # shutdown
            target = "READY TO SWITCH ON" if state != "QUICK STOP ACTIVE" else state
        elif word & 0x8F == 0x07:  # switch on (from Operation Enabled: disable operation)
            target = "SWITCHED ON" if state in ("READY TO SWITCH ON", "OPERATION ENABLED") else state
        elif word & 0x8F == 0x0F:  # enable operation
            target = (
                "OPERATION ENABLED" if state in ("READY TO SWITCH ON", "SWITCHED ON", "QUICK STOP ACTIVE") else state
            )
        else:
            target = state
        if state == "SWITCH ON DISABLED" and target not in ("READY TO SWITCH ON", state):
            target = state
        if target != state:
            self._set_state(target)

    def _on_sdo_write(self, index: int, subindex: int, od: canopen.objectdictionary.ODVariable, data: bytes) -> None:
        if index == 0x6060:
            mode = od.decode_raw(data)
            with self._lock:
                self._mode = mode
            # The display follows later: a master that reads it at once sees the old mode.
            threading.Timer(MODE_DISPLAY_LAG_S, self._show_mode, args=(mode,)).start()
        elif index == 0x6040:
            with self._lock:
                self._apply_controlword(od.decode_raw(data))

    def _show_mode(self, mode: int) -> None:
        with self._lock:
            self._store(0x6061, mode)

    def _on_command(self, pdo: canopen.pdo.PdoMap) -> None:
        with self._lock:
            if self.node.nmt.state != "OPERATIONAL":
                return
            code, argument = int(pdo[0].raw), int(pdo[1].raw)
            if code != POS:
                self.commands.append((code, argument))
            value, error = self._execute(code, argument)
            answer = self.node.tpdo[2]
            answer[0].raw, answer[1].raw, answer[2].raw = code, value, error
            answer.transmit()

    def _execute(self, code: int, argument: int) -> tuple[int, int]:
        if code == POS:
            return self.position_increments, EXECUTED
        if code in (GN, OST, CST):
            return 0, EXECUTED
        if code == SOR:
            self._source = argument
        elif code in (APCMOD, CONTMOD):
            self._analog = code == APCMOD
        elif code == LL:
            if argument > 0:
                self._upper = argument
            else:
                self._lower = argument
        elif code == HO:
            self._home = self._raw_position() - argument
        elif code == EN:
            if self._state == "FAULT":
                return 0, NOT_POSSIBLE
            self._set_state("OPERATION ENABLED")
        elif code == DI:
            self._set_state("SWITCH ON DISABLED")
        else:
            return 0, UNKNOWN_COMMAND
        return 0, EXECUTED
