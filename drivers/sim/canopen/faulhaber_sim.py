"""A simulated Faulhaber MCBL 3002 S CF controller on a python-can bus.

It is a canopen LocalNode with the dictionary of the controllers' EDS (drivers.canopen.object_dictionary, the same
file the master loads) on its own canopen Network, as a real controller has its own CAN interface, and it behaves as
the master must expect of the real one:

- NMT: boot-up message on power-up and on reset; pre-operational, operational, stopped. PDOs are processed and sent
  only when operational; entering operational sends the statusword once (event-driven TxPDO1).
- Node guarding: each remote request on 0x700 + node id is answered with the NMT state and the alternating toggle
  bit. Life guarding: once the master has guarded it (0x100C and 0x100D non-zero), a controller left unguarded for
  guard time x life time factor sends EMCY 0x8130 (and faults, if its fault switches say so).
- CiA 402: the controlword (RxPDO1, or 0x6040 by SDO) drives the state machine of drivers.canopen.cia402; every
  change of the statusword is sent in TxPDO1.
- FAULHABER commands (RxPDO2) answered in TxPDO2 (the command echoed, its result, the error code): EN, DI, SOR,
  APCMOD, CONTMOD, LL, HO, POS, GN; OST and CST answer 0 (the simulation models none of their flags).
- The motor (a ServoAxisChannel) is driven only in Operation Enabled, in FAULHABER mode (0x6060 = -1), with the
  analog set-value source (SOR 1) and analog positioning (APCMOD). Otherwise the analog input is ignored and the
  axis holds where it is. The target is the analog voltage mapped onto the LL range (+-10 V -> upper / lower limit).
- Faults: inject_fault(code) raises an EMCY with that code; the drive enters FAULT only if the fault switches
  (0x2320:03) are set, as on the real drive, whose default 0 leaves it in Operation Enabled after the EMCY. A fault
  reset (controlword bit 7 rising) clears it and sends the EMCY error reset. go_silent() kills the controller's CAN
  side outright.

Time: free-running (the default), a timer thread at tick_hz watches life guarding and the statusword on the
monotonic clock, as the real controller's firmware does. Stepped (stepped=True, for a simulated world on a
VirtualClock, which runs faster or slower than the wall clock): there is no timer thread; whoever steps the
simulated world calls tick(t_s) at each status period of instrument time, and the guard requests are stamped with
now_s() (the world's time), so life guarding is judged in instrument time like everything else in that world.

Threads: canopen delivers NMT commands, SDO requests, RxPDOs and guard requests on the network's notifier thread; the
timer thread (or the caller of tick()) watches life guarding and the statusword. One lock serialises them and the
test-facing methods. The simulation makes no SDO call of its own, so nothing waits on the notifier thread it runs on.

Over 400 lines because it is one device: NMT, SDO, PDOs, guarding, CiA 402 and the Faulhaber command channel of a
single controller, as its manual describes them together.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import canopen
from canopen.nmt import NMT_COMMANDS, NmtBase
from canopen.sdo import SdoAbortedError

from drivers.canopen.cia402 import (
    FAULT_RESET_BIT,
    DriveState,
    decode_controlword,
    device_transition,
    statusword_for,
)
from drivers.canopen.faulhaber_protocol import (
    ANALOG_FULL_SCALE_V,
    CommandStatus,
    FaulhaberCommand,
    SetValueSource,
)
from drivers.canopen.network import new_network, notifier_listeners
from drivers.canopen.object_dictionary import (
    CONTROLWORD,
    DEVICE_NAME,
    DEVICE_TYPE,
    ERROR_REGISTER,
    FAULHABER_MODE,
    FAULT_CONFIGURATION,
    FAULT_SWITCHES_SUBINDEX,
    GUARD_TIME,
    IDENTITY,
    LIFE_TIME_FACTOR,
    MODES_OF_OPERATION,
    MODES_OF_OPERATION_DISPLAY,
    POSITION_ACTUAL,
    SOFTWARE_VERSION,
    STATUSWORD,
    SUPPORTED_MODES,
    VELOCITY_ACTUAL,
    ControllerIdentity,
    declared_integer,
    declared_string,
    decode_integer,
    integer_value,
    load_object_dictionary,
)
from drivers.sim.canopen.motor_channel import MotorChannel

logger = logging.getLogger(__name__)

LIFE_GUARD_EMCY = 0x8130
_ABORT_VALUE_RANGE = 0x06090030
_NMT_STATE_CODE = {"INITIALISING": 0, "STOPPED": 4, "OPERATIONAL": 5, "PRE-OPERATIONAL": 127}
#: Factory position limits: wide enough not to matter until the master sets LL.
_DEFAULT_LIMIT_INCREMENTS = 1_800_000_000


def default_identity(od: canopen.ObjectDictionary, node_id: int) -> ControllerIdentity:
    """The identity the EDS declares, with a serial number of the node's own and a firmware string saying so."""
    return ControllerIdentity(
        device_type=declared_integer(od, DEVICE_TYPE),
        vendor_id=declared_integer(od, IDENTITY, 1),
        product_code=declared_integer(od, IDENTITY, 2),
        revision=0x0001_0005,
        serial_number=0x0005_0000 + node_id,
        device_name=declared_string(od, DEVICE_NAME),
        software_version=f"{declared_string(od, SOFTWARE_VERSION)} (simulated)",
    )


def error_register_for(emcy_code: int) -> int:
    """0x1001 for an active error: generic bit plus the class bit CiA 301 assigns to the EMCY code's range."""
    classes = {0x2: 0x02, 0x3: 0x04, 0x4: 0x08}
    register = 0x01 | classes.get(emcy_code >> 12, 0)
    if emcy_code & 0xFF00 == 0x8100:
        register |= 0x10  # communication
    elif emcy_code & 0xF000 == 0x8000:
        register |= 0x20  # device profile specific (following error and the like)
    return register


class _ControllerNmt(NmtBase):
    """The controller's NMT slave: state only, reactions delegated to the controller.

    canopen 2.4.1's NmtSlave starts a heartbeat producer on INITIALISING -> PRE-OPERATIONAL by reading 0x1017, which
    raises KeyError for a dictionary without it. The CF controllers have no heartbeat (they are node-guarded), so
    rather than adding an object the real device lacks, this slave keeps NmtBase's state bookkeeping and leaves
    boot-up, guarding and the effects of each command to FaulhaberControllerSim.
    """

    def __init__(self, node_id: int, on_command: Callable[[int], None]) -> None:
        super().__init__(node_id)
        self._react = on_command

    def on_command(self, can_id: int, data: bytearray, timestamp: float) -> None:
        command, node_id = struct.unpack_from("BB", data)
        if node_id in (self.id, 0):
            self._react(command)

    @property
    def state_code(self) -> int:
        return _NMT_STATE_CODE[self.state]


class _GuardRequestListener(can.Listener):
    """canopen drops remote frames before its subscribers see them, so node-guarding requests are caught here."""

    def __init__(self, cob_id: int, on_request: Callable[[], None]) -> None:
        self._cob_id = cob_id
        self._on_request = on_request

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_remote_frame and msg.arbitration_id == self._cob_id:
            self._on_request()


class FaulhaberControllerSim:
    """One simulated controller; start() is its power switch."""

    def __init__(
        self,
        node_id: int,
        motor: MotorChannel,
        channel: str,
        interface: str = "virtual",
        bitrate: int = 1_000_000,
        tick_hz: float = 200.0,
        identity: ControllerIdentity | None = None,
        target_window_increments: int = 20,
        now_s: Callable[[], float] | None = None,
        stepped: bool = False,
        eds_path: Path | None = None,
    ) -> None:
        self.node_id = node_id
        od = load_object_dictionary(node_id, eds_path)
        self.identity = identity or default_identity(od, node_id)
        self._motor = motor
        # Acceptance filter, as a CAN controller's hardware has: NMT (0x000) and the COB-IDs of this node only, so
        # the other controller's traffic is dropped in the bus's receive and never dispatched.
        filters = [{"can_id": 0x000, "can_mask": 0x7FF}, {"can_id": node_id, "can_mask": 0x07F}]
        self._bus_args = {"interface": interface, "channel": channel, "bitrate": bitrate, "can_filters": filters}
        self._tick_s = 1.0 / tick_hz
        self._now_s = now_s or time.monotonic
        self._stepped = stepped
        self._target_window = target_window_increments
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._timer: threading.Thread | None = None
        self._silent = False

        self._network = new_network()
        notifier_listeners(self._network).append(_GuardRequestListener(0x700 + node_id, self._on_guard_request))
        self._node = canopen.LocalNode(node_id, od)
        self._nmt = _ControllerNmt(node_id, self._on_nmt_command)
        # LocalNode annotates nmt as NmtSlave but uses only what NmtBase has (network, on_command).
        self._node.nmt = self._nmt  # type: ignore[assignment]
        self._network.add_node(self._node)
        self._node.add_read_callback(self._on_sdo_read)
        self._node.add_write_callback(self._on_sdo_write)
        self._node.rpdo.read(from_od=True)
        self._node.tpdo.read(from_od=True)
        self._node.rpdo[1].add_callback(self._on_controlword_pdo)
        self._node.rpdo[2].add_callback(self._on_command_pdo)
        self._reset_application()
        self._reset_communication_parameters()

    # ----------------------------------------------------------------------------------------- power and test hooks

    def start(self) -> None:
        """Power the controller up: it joins the bus and sends its boot-up message."""
        self._network.connect(**self._bus_args)
        with self._lock:
            self._boot()
        if not self._stepped:
            self._timer = threading.Thread(target=self._run_timer, name=f"faulhaber-sim-{self.node_id}", daemon=True)
            self._timer.start()

    def tick(self, t_s: float) -> None:
        """A stepped controller's status period at instrument time t_s: life guarding, then the statusword."""
        if not self._stepped:
            raise RuntimeError(f"node {self.node_id}: tick() drives a stepped controller; this one runs its own timer")
        with self._lock:
            if not self._silent and self._network.bus is not None:
                self._check_life_guarding(t_s)
                self._publish_statusword()

    def close(self) -> None:
        self._stop.set()
        if self._timer is not None:
            self._timer.join()
        with self._lock:
            self._motor.set_powered(False)
        if self._network.bus is not None:
            self._network.disconnect()

    def inject_fault(self, emcy_code: int) -> None:
        """An error the drive detects itself (e.g. 0x2310 over-current, 0x8611 following error)."""
        if not 0x1000 <= emcy_code <= 0xFFFF:
            raise ValueError(f"EMCY error code must be 0x1000..0xFFFF, not 0x{emcy_code:X}")
        with self._lock:
            self._report_error(emcy_code)

    def go_silent(self) -> None:
        """The controller dies: no more guarding answers, SDO, PDO or EMCY; its motor stops."""
        with self._lock:
            self._silent = True
            self._motor.set_powered(False)
        self.close()

    @property
    def nmt_state(self) -> str:
        return self._nmt.state

    @property
    def drive_state(self) -> DriveState:
        return self._drive_state

    @property
    def target_increments(self) -> int:
        """Where the analog input asks the motor to be (in the homed frame), whether or not it is driven."""
        volts = max(-ANALOG_FULL_SCALE_V, min(ANALOG_FULL_SCALE_V, self._motor.analog_input_v()))
        limit = self._upper_limit if volts >= 0 else -self._lower_limit
        return round(volts / ANALOG_FULL_SCALE_V * limit)

    # -------------------------------------------------------------------------------------------------- NMT

    def _boot(self) -> None:
        self._nmt.send_command(NMT_COMMANDS["RESET COMMUNICATION"])
        self._network.send_message(0x700 + self.node_id, bytes([0]))
        self._nmt.send_command(NMT_COMMANDS["PRE-OPERATIONAL"])

    def _on_nmt_command(self, command: int) -> None:
        with self._lock:
            if self._silent:
                return
            if command == NMT_COMMANDS["RESET"]:
                self._reset_application()
                self._reset_communication_parameters()
                self._boot()
            elif command == NMT_COMMANDS["RESET COMMUNICATION"]:
                self._reset_communication_parameters()
                self._boot()
            elif command in (NMT_COMMANDS["OPERATIONAL"], NMT_COMMANDS["STOPPED"], NMT_COMMANDS["PRE-OPERATIONAL"]):
                self._nmt.send_command(command)
                if command == NMT_COMMANDS["OPERATIONAL"]:
                    self._publish_statusword(force=True)
            else:
                logger.warning("node %d: ignoring NMT command 0x%02X", self.node_id, command)

    def _reset_communication_parameters(self) -> None:
        self._guard_time_ms = 0
        self._life_time_factor = 0
        self._last_guard_request_s: float | None = None
        self._toggle = 0

    def _reset_application(self) -> None:
        self._drive_state = DriveState.SWITCH_ON_DISABLED
        self._motor.set_powered(False)
        self._last_controlword = 0
        self._mode = FAULHABER_MODE
        self._set_value_source = SetValueSource.DIGITAL
        self._analog_positioning = False
        self._upper_limit = _DEFAULT_LIMIT_INCREMENTS
        self._lower_limit = -_DEFAULT_LIMIT_INCREMENTS
        self._home_offset = 0
        self._fault_switches = 0
        self._fault_code = 0
        self._last_statusword: int | None = None

    @property
    def _operational(self) -> bool:
        return self._nmt.state == "OPERATIONAL"

    # ------------------------------------------------------------------------------------------- node guarding

    def _on_guard_request(self) -> None:
        """Runs as a python-can listener, outside canopen's exception guard: a failed send must not kill the
        notifier (it happens while the bus is closing)."""
        with self._lock:
            if self._silent:
                return
            self._last_guard_request_s = self._now_s()
            try:
                self._network.send_message(0x700 + self.node_id, bytes([self._nmt.state_code | (self._toggle << 7)]))
            except (can.CanError, RuntimeError) as error:
                logger.warning("node %d: guarding answer not sent: %s", self.node_id, error)
                return
            self._toggle ^= 1

    def _check_life_guarding(self, now_s: float) -> None:
        life_time_s = self._guard_time_ms * self._life_time_factor / 1000.0
        if life_time_s <= 0 or self._last_guard_request_s is None:
            return
        if now_s - self._last_guard_request_s > life_time_s:
            logger.warning("node %d: not guarded for %.0f ms: life guarding event", self.node_id, life_time_s * 1e3)
            self._last_guard_request_s = None
            self._report_error(LIFE_GUARD_EMCY)

    # ---------------------------------------------------------------------------------------------- CiA 402

    def _position(self) -> int:
        return self._motor.position_increments() - self._home_offset

    def _statusword(self) -> int:
        driven = self._motor_driven()
        reached = driven and abs(self._position() - self.target_increments) <= self._target_window
        return statusword_for(self._drive_state, target_reached=reached)

    def _motor_driven(self) -> bool:
        return (
            self._drive_state is DriveState.OPERATION_ENABLED
            and self._mode == FAULHABER_MODE
            and self._set_value_source is SetValueSource.ANALOG
            and self._analog_positioning
        )

    def _set_drive_state(self, state: DriveState) -> None:
        self._drive_state = state
        self._update_power()

    def _update_power(self) -> None:
        driven = self._motor_driven()
        if driven:
            self._check_analog_scale()
        self._motor.set_powered(driven)
        self._publish_statusword()

    def _check_analog_scale(self) -> None:
        """The simulated mechanics apply the instrument's scale; an LL range that disagrees would move a real motor
        differently, which this coupling cannot show, so say so."""
        mechanics_limit = self._motor.increments_per_v * ANALOG_FULL_SCALE_V
        for limit in (self._upper_limit, -self._lower_limit):
            if abs(limit - mechanics_limit) > 1.0:
                logger.warning(
                    "node %d: LL range %d does not match the simulated mechanics' %.0f increments at "
                    "%.0f V; the simulated motor follows the mechanics",
                    self.node_id,
                    limit,
                    mechanics_limit,
                    ANALOG_FULL_SCALE_V,
                )

    def _apply_controlword(self, controlword: int) -> None:
        rising_reset = bool(controlword & FAULT_RESET_BIT) and not self._last_controlword & FAULT_RESET_BIT
        self._last_controlword = controlword
        if self._drive_state is DriveState.FAULT:
            if rising_reset:
                self._clear_fault()
            return
        self._set_drive_state(device_transition(self._drive_state, decode_controlword(controlword)))

    @property
    def _may_send_emcy(self) -> bool:
        return not self._silent and self._nmt.state in ("PRE-OPERATIONAL", "OPERATIONAL")

    def _report_error(self, emcy_code: int) -> None:
        """An error the drive detects: the EMCY, then FAULT if the fault switches (any set) say so."""
        self._fault_code = emcy_code
        if self._may_send_emcy:
            self._node.emcy.send(emcy_code, error_register_for(emcy_code))
        if self._fault_switches:
            self._set_drive_state(DriveState.FAULT)

    def _clear_fault(self) -> None:
        self._fault_code = 0
        if self._may_send_emcy:
            self._node.emcy.reset()
        self._set_drive_state(DriveState.SWITCH_ON_DISABLED)

    def _publish_statusword(self, force: bool = False) -> None:
        statusword = self._statusword()
        if self._silent or not self._operational or (statusword == self._last_statusword and not force):
            return
        self._last_statusword = statusword
        tpdo = self._node.tpdo[1]
        tpdo[0].raw = statusword
        tpdo.transmit()

    def _on_controlword_pdo(self, pdo: canopen.pdo.PdoMap) -> None:
        with self._lock:
            if self._operational and not self._silent:
                self._apply_controlword(integer_value(pdo[0]))

    # -------------------------------------------------------------------------------------- FAULHABER commands

    def _on_command_pdo(self, pdo: canopen.pdo.PdoMap) -> None:
        with self._lock:
            if not self._operational or self._silent:
                return
            command, argument = integer_value(pdo[0]), integer_value(pdo[1])
            value, status = self._execute(command, argument)
            answer = self._node.tpdo[2]
            answer[0].raw = command  # 0x2301:01, the command echoed
            answer[1].raw = value  # 0x2302:01
            answer[2].raw = status  # 0x2302:02
            answer.transmit()

    def _execute(self, command: int, argument: int) -> tuple[int, CommandStatus]:
        try:
            code = FaulhaberCommand(command)
        except ValueError:
            return 0, CommandStatus.UNKNOWN_COMMAND
        if code is FaulhaberCommand.POS:
            return self._position(), CommandStatus.OK
        if code is FaulhaberCommand.GN:
            return round(self._motor.velocity_rpm()), CommandStatus.OK
        if code in (FaulhaberCommand.OST, FaulhaberCommand.CST):
            return 0, CommandStatus.OK
        if code is FaulhaberCommand.EN:
            if self._drive_state is DriveState.FAULT:
                return 0, CommandStatus.NOT_AVAILABLE
            self._set_drive_state(DriveState.OPERATION_ENABLED)
        elif code is FaulhaberCommand.DI:
            if self._drive_state is not DriveState.FAULT:
                self._set_drive_state(DriveState.SWITCH_ON_DISABLED)
        elif code is FaulhaberCommand.SOR:
            try:
                self._set_value_source = SetValueSource(argument)
            except ValueError:
                return 0, CommandStatus.INVALID_PARAMETER
        elif code in (FaulhaberCommand.APCMOD, FaulhaberCommand.CONTMOD):
            self._analog_positioning = code is FaulhaberCommand.APCMOD
        elif code is FaulhaberCommand.LL:
            if argument == 0:
                return 0, CommandStatus.INVALID_PARAMETER
            if argument > 0:
                self._upper_limit = argument
            else:
                self._lower_limit = argument
        elif code is FaulhaberCommand.HO:
            self._home_offset = self._motor.position_increments() - argument
        self._update_power()
        return 0, CommandStatus.OK

    # ------------------------------------------------------------------------------------------------- SDO

    def _on_sdo_read(self, index: int, subindex: int, od: canopen.objectdictionary.ODVariable) -> int | str | None:
        with self._lock:
            identity = self.identity
            live: dict[tuple[int, int], int | str] = {
                (DEVICE_TYPE, 0): identity.device_type,
                (ERROR_REGISTER, 0): error_register_for(self._fault_code) if self._fault_code else 0,
                (DEVICE_NAME, 0): identity.device_name,
                (SOFTWARE_VERSION, 0): identity.software_version,
                (GUARD_TIME, 0): self._guard_time_ms,
                (LIFE_TIME_FACTOR, 0): self._life_time_factor,
                (IDENTITY, 1): identity.vendor_id,
                (IDENTITY, 2): identity.product_code,
                (IDENTITY, 3): identity.revision,
                (IDENTITY, 4): identity.serial_number,
                (CONTROLWORD, 0): self._last_controlword,
                (STATUSWORD, 0): self._statusword(),
                (MODES_OF_OPERATION, 0): self._mode,
                (MODES_OF_OPERATION_DISPLAY, 0): self._mode,
                (FAULT_CONFIGURATION, FAULT_SWITCHES_SUBINDEX): self._fault_switches,
                (POSITION_ACTUAL, 0): self._position(),
                (VELOCITY_ACTUAL, 0): round(self._motor.velocity_rpm()),
            }
            return live.get((index, subindex))

    def _on_sdo_write(self, index: int, subindex: int, od: canopen.objectdictionary.ODVariable, data: bytes) -> None:
        if index not in (GUARD_TIME, LIFE_TIME_FACTOR, CONTROLWORD, MODES_OF_OPERATION, FAULT_CONFIGURATION):
            return
        value = decode_integer(od, data)
        with self._lock:
            if index == GUARD_TIME:
                self._guard_time_ms = value
            elif index == LIFE_TIME_FACTOR:
                self._life_time_factor = value
            elif index == FAULT_CONFIGURATION:
                if subindex == FAULT_SWITCHES_SUBINDEX:
                    self._fault_switches = value
            elif index == CONTROLWORD:
                self._apply_controlword(value)
            elif index == MODES_OF_OPERATION:
                if value not in SUPPORTED_MODES:
                    raise SdoAbortedError(_ABORT_VALUE_RANGE)
                self._mode = value
                self._update_power()

    # ------------------------------------------------------------------------------------------------ timer

    def _run_timer(self) -> None:
        last_s = self._now_s()
        while not self._stop.wait(self._tick_s):
            now_s = self._now_s()
            # A tick that comes late means this process was not scheduled, and the guard requests that arrived
            # meanwhile still wait in the receive queue: judge life guarding as of when the tick was due. A real
            # controller has a processor of its own; the simulated one shares the console's.
            late_s = max(0.0, now_s - last_s - self._tick_s)
            last_s = now_s
            with self._lock:
                if self._silent:
                    return
                self._check_life_guarding(now_s - late_s)
                self._publish_statusword()
