"""The CANopen master for the instrument's two Faulhaber MCBL 3002 S CF controllers.

This is the driver run against the real controllers (and, unchanged, against drivers.sim.canopen.faulhaber_sim). It
does what CAN does on the instrument: bring the controllers up, switch the motors' power stages on and off, reset
faults, home, and read position and statusword back at rates.can_status_hz. The position set-values are analog
voltages from the DAQ, configured here (SOR 1, APCMOD, LL) but never sent over CAN. The object dictionary is the
EDS's ([can] eds_file, or the one shipped in drivers/canopen/eds).

start(), per controller:
  1. NMT reset communication, then wait for the boot-up message (so a controller that booted before the master was
     listening is also seen);
  2. pre-operational, by SDO: device type (must be a CiA 402 drive), identity 0x1018, device name 0x1008 and
     firmware 0x100A; guard time 0x100C and life time factor 0x100D; fault switches 0x2320:03 = every error (the
     default 0 leaves a drive enabled after an EMCY); modes of operation 0x6060 = -1 (FAULHABER mode; written
     directly, as canopen's BaseNode402.op_mode knows neither -1 nor a drive without 0x6502), then 0x6061 polled
     until it shows the mode (it may lag the write); the PDO maps read back and checked against the EDS's;
  3. node guarding from the master, then NMT operational (confirmed by the guarding answers); PDOs work only now,
     so the FAULHABER commands that need RxPDO2 come after it;
  4. a fault left from before is reset; the drive is put in Switch On Disabled; SOR 1, LL +-range, APCMOD;
  5. the position query (POS on the FAULHABER channel) is sent at the status rate and answered in TxPDO2; start()
     returns once each controller has answered it.
The fixed CF maps carry the statusword in TxPDO1 (sent on change) but no position object, hence the query.
power_on() then walks CiA 402 to Operation Enabled by controlword (shutdown, switch on, enable operation), checking
the statusword after each step within can.response_timeout_s.

Supervision, reported once per cause through on_fault(cause) and kept in state() until reset_fault():
  - node guarding: a controller is lost when life_time_factor guard requests in a row went unanswered, each judged
    when the next request is actually sent, so a supervisor thread that runs late (a loaded machine) sends late and
    judges late and does not mistake its own delay for a silent controller; a toggle bit that does not alternate,
    an NMT state other than operational, or a boot-up message (the controller rebooted) also fault;
  - the position readback, judged the same way: stale after can.stale_periods unanswered queries;
  - EMCY messages, to which the master reacts itself (the README's fault policy under "CANopen"): the drive that sent
    it is switched to Switch On Disabled at once, as its fault switches may leave it enabled; the other drive holds;
  - the statusword leaving Operation Enabled while the motors are meant to be powered;
  - the CAN bus: a send that fails (a bus-off raises here) or an error frame, reported as "CAN bus: ...".
Each cause also reaches whoever reads the position: measured_deg() raises it once (ControllerFault, or
ReadbackStaleError for a stale readback). The engine reads the readback on its control thread every few ticks and
faults on anything a driver raises, so a controller fault stops the instrument on the engine's own thread within a
few control periods, without a callback from the CAN threads into the engine.

Time. Every age is measured on the Clock the master is given (a RealClock of its own if none), i.e. in the
instrument's time. Free-running (the default, for the real controllers): a supervisor thread sends the guard
requests and position queries when due and judges their answers, so a send failure is seen where it happens.
Stepped (stepped=True, for the simulated instrument, drivers.sim.canopen.sim_bus): there is no such thread; whoever
advances the instrument's time calls step_to(t_s) at each status period, which does the same cycle, waits for the
answers and so judges at t_s. On a VirtualClock the instrument's time stands still during a step, so on the simulated
bus an answer arrives in no instrument time at all, and a run is as deterministic as the world it is stepped by.

Shutdown: power_off() tries every step on both drives before it raises one CanopenFault naming what failed; close()
never raises: it tries each step, logs what failed and always stops the supervisor and python-can's notifier and
releases the bus.

Threads: canopen calls the PDO, EMCY and guarding callbacks on its notifier thread; the supervisor thread (or the
caller of step_to()) sends the cyclic frames and judges them. on_fault may be called on any of them: it must return
quickly and must not call back into this driver (the driver waits on the notifier thread for answers, so a blocking
handler would stall it). No callback makes an SDO call; the EMCY reaction only sends a controlword, under a lock of
its own. The public methods are meant for one caller thread (the engine's); measured_deg() and state() may be
called from any thread.

Over 400 lines because bring-up, supervision (guarding, EMCY, the bus), the power and fault commands and the
readback act on the same per-controller state and share its lock; the protocol tables and the object dictionary are
already in modules of their own.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, TypeVar

import can
import canopen
from canopen.emcy import EmcyError
from canopen.nmt import NMT_COMMANDS, NMT_STATES
from canopen.objectdictionary import ODVariable
from canopen.pdo import PdoMap
from canopen.profiles.p402 import State402

from drivers.canopen.bus_errors import ErrorFrameListener, describe_error_frame
from drivers.canopen.can_log import ReceivedOnly, log_writer_for, open_traffic_log
from drivers.canopen.cia402 import DriveState, state_from_statusword
from drivers.canopen.config import CanConfig
from drivers.canopen.cyclic_requests import CyclicRequest
from drivers.canopen.faulhaber_protocol import (
    CommandResult,
    FaulhaberCommand,
    SetValueSource,
    analog_limit_increments,
    command_name,
)
from drivers.canopen.network import new_network, notifier_listeners
from drivers.canopen.object_dictionary import (
    CIA402_PROFILE,
    COMMAND_ARGUMENT_SUBINDEX,
    COMMAND_CODE_SUBINDEX,
    CONTROLWORD,
    DEVICE_NAME,
    DEVICE_TYPE,
    FAULHABER_COMMAND,
    FAULHABER_MODE,
    FAULHABER_RESULT,
    FAULT_CONFIGURATION,
    FAULT_SWITCHES_SUBINDEX,
    GUARD_TIME,
    IDENTITY,
    LIFE_TIME_FACTOR,
    MODES_OF_OPERATION,
    MODES_OF_OPERATION_DISPLAY,
    RESULT_ERROR_SUBINDEX,
    RESULT_VALUE_SUBINDEX,
    SHIPPED_EDS,
    SOFTWARE_VERSION,
    STATUSWORD,
    ControllerIdentity,
    PdoLayout,
    integer_value,
    load_object_dictionary,
    pdo_layouts,
)
from engine.clock import RealClock
from engine.config import InstrumentConfig

logger = logging.getLogger(__name__)

FaultHandler = Callable[[str], None]
T = TypeVar("T")


class TimeSource(Protocol):
    """What the master needs of a clock (every engine.clock.Clock is one): the instrument's time in seconds."""

    def now_s(self) -> float: ...


#: What the EMCY codes a CF controller sends mean, beyond the class canopen names.
EMCY_MEANINGS = {
    0x2310: "over-current",
    0x3210: "over-voltage",
    0x3220: "under-voltage",
    0x4310: "over-temperature",
    0x8110: "CAN overrun",
    0x8130: "life guarding error: the controller was not guarded in time",
    0x8611: "following error",
}

_OPERATIONAL_CODE = 5
_BOOTUP_CODE = 0
#: The supervisor's longest sleep: how late after close() it notices, and how finely it keeps the schedule.
_SUPERVISOR_TICK_S = 0.005
#: Between reads of 0x6061 while waiting for the mode to show.
_MODE_POLL_S = 0.01
_STALE_KEY = "stale"
_GUARDING_KEY = "guarding"
_BOOTUP_KEY = "bootup"
_BUS_KEY = "bus"
#: Tolerance when comparing instrument times with the cyclic schedule: stepped times are float sums of the physics
#: step, and a time exactly at its due time must not be judged differently from run to run.
_SCHEDULE_EPS_S = 1e-9


class CanopenFault(RuntimeError):
    """The motor controllers cannot do what was asked; the message names the controller (or the bus) and the reason."""


class BringUpError(CanopenFault):
    """A controller could not be brought up."""


class ReadbackStaleError(CanopenFault):
    """The position readback is missing or older than the configured number of status periods."""


class ControllerFault(CanopenFault):
    """A fault the supervision reported: EMCY, a lost or rebooted node, a drive off unasked, the bus."""


@dataclass(frozen=True, slots=True)
class ControllerState:
    """A diagnostic snapshot of one controller as the master sees it."""

    node_id: int
    axis: str
    nmt_state: str
    drive_state: str
    statusword: int | None
    position_increments: int | None
    readback_age_s: float | None
    readback_count: int
    power_requested: bool
    identity: ControllerIdentity | None
    faults: tuple[str, ...]


@dataclass
class _Controller:
    """Per-controller bookkeeping; fields written on the notifier thread are guarded by `changed`."""

    node: canopen.RemoteNode
    node_id: int
    axis: int
    changed: threading.Condition = field(default_factory=threading.Condition)
    command_lock: threading.Lock = field(default_factory=threading.Lock)
    controlword_lock: threading.Lock = field(default_factory=threading.Lock)
    booted: threading.Event = field(default_factory=threading.Event)
    identity: ControllerIdentity | None = None
    statusword: int | None = None
    position: tuple[int, float] | None = None
    readback_count: int = 0
    query: bytes = b""
    guard_count: int = 0
    pending_command: int | None = None
    answer: CommandResult | None = None
    guard_state_code: int | None = None
    expected_toggle: int | None = None
    guard: CyclicRequest = field(default_factory=CyclicRequest)
    readback: CyclicRequest = field(default_factory=CyclicRequest)
    guarding: bool = False
    polling: bool = False
    rebooted: bool = False
    expect_operational: bool = False
    expect_enabled: bool = False
    #: Positions in TxPDO2 of the command echo, result and error code; in RxPDO2 of the code and argument.
    result_slots: tuple[int, int, int] = (0, 1, 2)
    command_slots: tuple[int, int] = (0, 1)
    faults: list[str] = field(default_factory=list)
    fault_keys: set[str] = field(default_factory=set)

    @property
    def name(self) -> str:
        return f"node {self.node_id} ({'xy'[self.axis]} axis)"

    @property
    def drive_state(self) -> DriveState | None:
        if self.statusword is None:
            return None
        try:
            return state_from_statusword(self.statusword)
        except ValueError:
            return None


class FaulhaberMotors:
    """The two controllers (node_ids[0] = x axis, analog channel 1; node_ids[1] = y) as engine.ports.MotorAxes."""

    def __init__(
        self,
        config: InstrumentConfig,
        can: CanConfig,
        on_fault: FaultHandler | None = None,
        log_file: Path | str | None = None,
        clock: TimeSource | None = None,
        stepped: bool = False,
    ) -> None:
        self.on_fault = on_fault
        self._now_s = (clock or RealClock()).now_s
        self._stepped = stepped
        self._can = can
        self._eds_path = can.eds_file or SHIPPED_EDS
        self._actuator = config.actuator
        self._status_period_s = 1.0 / config.rates.can_status_hz
        self._guard_s = self._can.guard_time_ms / 1000.0
        self._deg_per_increment = 360.0 / (self._actuator.increments_per_rev * self._actuator.gear_ratio)
        self._log_path = Path(log_file) if log_file is not None else self._can.log_file
        if self._log_path is not None:
            log_writer_for(self._log_path)
        self._network = new_network()
        notifier_listeners(self._network).append(ErrorFrameListener(self._on_error_frame))
        self._controllers = tuple(
            self._add_controller(node_id, axis) for axis, node_id in enumerate(self._can.node_ids)
        )
        self._stop_supervisor = threading.Event()
        self._supervisor: threading.Thread | None = None
        self._started = False
        self._cycling = False
        self._next_query_s = 0.0
        self._next_guard_s = 0.0
        self._undelivered: list[tuple[str, str]] = []
        self._undelivered_lock = threading.Lock()
        self._bus_faults: list[str] = []

    def _add_controller(self, node_id: int, axis: int) -> _Controller:
        node = canopen.RemoteNode(node_id, load_object_dictionary(node_id, self._can.eds_file))
        node.sdo.RESPONSE_TIMEOUT = self._can.response_timeout_s
        self._network.add_node(node)
        controller = _Controller(node, node_id, axis)
        self._network.subscribe(0x700 + node_id, lambda _id, data, _ts: self._on_guard_answer(controller, data))
        node.emcy.add_callback(lambda emcy: self._on_emcy(controller, emcy))
        return controller

    @property
    def bus(self) -> can.BusABC | None:
        """The python-can bus the master is on (None before start() and after close()), for diagnostics."""
        return self._network.bus

    # ------------------------------------------------------------------------------------------------- life cycle

    def start(self) -> None:
        """Open the bus and bring both controllers up to NMT operational, configured, power stages off."""
        if self._started:
            raise CanopenFault("the CANopen master is already started")
        self._started = True
        try:
            self._connect()
            self._cycling = True
            now_s = self._now_s()
            self._next_guard_s = now_s
            self._next_query_s = now_s
            if not self._stepped:
                self._supervisor = threading.Thread(target=self._supervise, name="canopen-supervisor", daemon=True)
                self._supervisor.start()
            for controller in self._controllers:
                self._bring_up(controller)
            self._start_polling(self._controllers)
            if self._stepped:  # bring-up sent the first request and query; step_to() sends the next when due
                now_s = self._now_s()
                self._next_query_s = now_s + self._status_period_s
                self._next_guard_s = now_s + self._guard_s
        except BaseException:
            self.close()
            raise

    def _connect(self) -> None:
        bus_args: dict[str, object] = {
            "interface": self._can.interface,
            "channel": self._can.channel,
            "bitrate": self._can.bitrate,
        }
        writer = None
        if self._log_path is not None:
            try:
                writer = open_traffic_log(self._log_path)
            except OSError as error:
                raise CanopenFault(f"CAN log {self._log_path}: cannot be created: {error.strerror}") from None
            listeners = notifier_listeners(self._network)
            listeners[0] = ReceivedOnly(listeners[0])
            listeners.append(writer)
            bus_args["receive_own_messages"] = True
        try:
            self._network.connect(**bus_args)
        except (can.CanError, OSError, ValueError) as error:
            if writer is not None:
                writer.stop()
            raise CanopenFault(
                f"cannot open CAN interface {self._can.interface!r} channel {self._can.channel!r}: {error}"
            ) from None

    def close(self) -> None:
        """Power the motors off, stop supervision and guarding (disabling life guarding first), close the bus.

        Never raises: each step is tried whatever the one before did, and a failure is logged. The supervisor and
        python-can's notifier are always stopped and the bus released.
        """
        self._cycling = False
        self._stop_supervisor.set()
        if self._supervisor is not None:
            self._supervisor.join()
            self._supervisor = None
        if self._network.bus is None:
            return
        try:
            if any(controller.expect_enabled for controller in self._controllers):
                self.power_off()
        except Exception as error:
            logger.error("while closing: %s", error)
        for controller in self._controllers:
            if controller.guarding and not controller.fault_keys & {_GUARDING_KEY, _BUS_KEY}:
                self._disable_life_guarding(controller)
            controller.guarding = False
            controller.polling = False
            controller.expect_operational = False
        self._disconnect()

    def _disconnect(self) -> None:
        network = self._network
        try:
            network.disconnect()
        except Exception as error:  # canopen re-raises a notifier-thread failure here; the bus must still close
            logger.error("CAN bus: while closing: %s", error)
        if network.bus is None:  # disconnect() got as far as closing the bus (its last check may have raised)
            return
        if network.notifier is not None:
            try:
                network.notifier.stop(network.NOTIFIER_SHUTDOWN_TIMEOUT)
            except Exception as error:
                logger.error("CAN bus: stopping the receive thread: %s", error)
        try:
            network.bus.shutdown()
        except Exception as error:
            logger.error("CAN bus: shutting the interface down: %s", error)
        network.bus = None

    def _disable_life_guarding(self, controller: _Controller) -> None:
        """A controller left guarded by nobody would fault on its own life guarding, so guard time 0 first."""
        try:
            controller.node.sdo[GUARD_TIME].raw = 0
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError, can.CanError, RuntimeError) as error:
            logger.warning("%s: could not disable life guarding: %s", controller.name, error)

    def __enter__(self) -> FaulhaberMotors:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ----------------------------------------------------------------------------------------------- bring-up

    @contextmanager
    def _step(self, controller: _Controller, what: str) -> Iterator[None]:
        try:
            yield
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as error:
            raise BringUpError(f"{controller.name}: {what} failed: {error}") from None
        except (can.CanError, RuntimeError) as error:
            raise BringUpError(self._bus_failure(f"{controller.name}: {what}", error)) from None

    def _bring_up(self, controller: _Controller) -> None:
        node = controller.node
        with controller.changed:
            controller.guarding = False
            controller.polling = False
            controller.expect_operational = False
            controller.rebooted = False
            controller.statusword = None
        controller.booted.clear()
        self._send_checked(
            controller, "NMT reset communication", lambda: node.nmt.send_command(NMT_COMMANDS["RESET COMMUNICATION"])
        )
        if not controller.booted.wait(self._can.bootup_timeout_s):
            raise BringUpError(
                f"{controller.name}: no boot-up message within {self._can.bootup_timeout_s} s of NMT reset "
                f"communication: is the controller powered, at node id {controller.node_id} "
                f"and at {self._can.bitrate} bit/s?"
            )
        controller.identity = self._read_identity(controller)
        with self._step(controller, "configuring node guarding (0x100C / 0x100D)"):
            node.sdo[GUARD_TIME].raw = self._can.guard_time_ms
            node.sdo[LIFE_TIME_FACTOR].raw = self._can.life_time_factor
        self._configure_fault_switches(controller)
        self._select_faulhaber_mode(controller)
        self._check_pdo_maps(controller)
        node.tpdo[1].add_callback(lambda pdo: self._on_statusword(controller, pdo))
        node.tpdo[2].add_callback(lambda pdo: self._on_result(controller, pdo))

        # CiA 301: the first guarding answer after a boot-up carries toggle bit 0.
        with controller.changed:
            controller.expected_toggle = 0
            controller.guard.clear()
            controller.guard_state_code = None
        self._send_checked(controller, "NMT operational", lambda: node.nmt.send_command(NMT_COMMANDS["OPERATIONAL"]))
        if self._stepped:
            # One request here; step_to() sends the rest. Frames are handled in order, so the answer reports the
            # state the NMT command left.
            self._guard_tick(controller, self._now_s())
        controller.guarding = True
        self._wait(
            controller,
            lambda waited: waited.guard_state_code == _OPERATIONAL_CODE,
            self._can.response_timeout_s + 2 * self._guard_s,
            BringUpError,
            "NMT operational",
        )
        controller.expect_operational = True

        with self._step(controller, "reading the statusword 0x6041"):
            statusword = node.sdo[STATUSWORD].raw
        with controller.changed:
            if controller.statusword is None:
                controller.statusword = statusword
        if controller.drive_state is DriveState.FAULT:
            self._fault_reset(controller, BringUpError)
        self._controlword(controller, State402.CW_DISABLE_VOLTAGE)
        self._wait_drive(controller, DriveState.SWITCH_ON_DISABLED, BringUpError)
        limit = analog_limit_increments(self._actuator)
        for command, argument in (
            (FaulhaberCommand.SOR, SetValueSource.ANALOG),
            (FaulhaberCommand.LL, limit),
            (FaulhaberCommand.LL, -limit),
            (FaulhaberCommand.APCMOD, 0),
        ):
            self._command(controller, command, int(argument), BringUpError)
        logger.info(
            "%s up: %s, firmware %s",
            controller.name,
            controller.identity.device_name,
            controller.identity.software_version,
        )

    def _read_identity(self, controller: _Controller) -> ControllerIdentity:
        sdo = controller.node.sdo
        with self._step(controller, "reading the identity (0x1000, 0x1018, 0x1008, 0x100A)"):
            identity = ControllerIdentity(
                device_type=sdo[DEVICE_TYPE].raw,
                vendor_id=sdo[IDENTITY][1].raw,
                product_code=sdo[IDENTITY][2].raw,
                revision=sdo[IDENTITY][3].raw,
                serial_number=sdo[IDENTITY][4].raw,
                device_name=sdo[DEVICE_NAME].raw,
                software_version=sdo[SOFTWARE_VERSION].raw,
            )
        if identity.device_type & 0xFFFF != CIA402_PROFILE:
            raise BringUpError(
                f"{controller.name}: device type 0x{identity.device_type:08X} is not a CiA 402 drive: "
                f"is this node a motor controller?"
            )
        return identity

    def _configure_fault_switches(self, controller: _Controller) -> None:
        """0x2320:03 = every error class: the drive then enters FAULT on its own errors (its default, 0, only sends
        an EMCY and stays enabled). Every bit the object holds is set, so the value does not depend on a bit table;
        the EMCY reaction below does not rely on it either."""
        entry = controller.node.sdo[FAULT_CONFIGURATION][FAULT_SWITCHES_SUBINDEX]
        all_errors = (1 << 8 * ODVariable.STRUCT_TYPES[entry.od.data_type].size) - 1
        with self._step(controller, f"setting the fault switches (0x2320:03 = 0x{all_errors:X})"):
            entry.raw = all_errors
            written = entry.raw
        if written != all_errors:
            raise BringUpError(
                f"{controller.name}: fault switches 0x2320:03 read back 0x{written:X}, not 0x{all_errors:X}"
            )

    def _select_faulhaber_mode(self, controller: _Controller) -> None:
        """0x6060 = -1, then 0x6061 polled until it shows the mode: the display may lag the write."""
        sdo = controller.node.sdo
        with self._step(controller, "selecting FAULHABER mode (0x6060 = -1)"):
            sdo[MODES_OF_OPERATION].raw = FAULHABER_MODE
            deadline = time.monotonic() + self._can.response_timeout_s
            while (mode := sdo[MODES_OF_OPERATION_DISPLAY].raw) != FAULHABER_MODE and time.monotonic() < deadline:
                time.sleep(_MODE_POLL_S)
        if mode != FAULHABER_MODE:
            raise BringUpError(
                f"{controller.name}: modes of operation display is {mode}, not {FAULHABER_MODE}, "
                f"{self._can.response_timeout_s:.3g} s after the write"
            )

    def _check_pdo_maps(self, controller: _Controller) -> None:
        node = controller.node
        with self._step(controller, "reading the PDO configuration"):
            node.tpdo.read()
            node.rpdo.read()
        layouts = {(layout.transmit, layout.number): layout for layout in pdo_layouts(node.object_dictionary)}
        for (transmit, number), layout in layouts.items():
            pdo = (node.tpdo if transmit else node.rpdo)[number]
            mapped = tuple((var.index, var.subindex, var.length) for var in pdo.map)
            if not pdo.enabled or pdo.cob_id != layout.cob_id or mapped != layout.entries:
                raise BringUpError(
                    f"{controller.name}: {pdo.name} is {'enabled' if pdo.enabled else 'disabled'} at COB-ID "
                    f"0x{pdo.cob_id:X} mapping {_describe_map(mapped)}; the EDS {self._eds_path.name} has "
                    f"0x{layout.cob_id:X} mapping {_describe_map(layout.entries)}"
                )
        controller.result_slots = (
            _slot(layouts[(True, 2)], FAULHABER_COMMAND, COMMAND_CODE_SUBINDEX, self._eds_path),
            _slot(layouts[(True, 2)], FAULHABER_RESULT, RESULT_VALUE_SUBINDEX, self._eds_path),
            _slot(layouts[(True, 2)], FAULHABER_RESULT, RESULT_ERROR_SUBINDEX, self._eds_path),
        )
        controller.command_slots = (
            _slot(layouts[(False, 2)], FAULHABER_COMMAND, COMMAND_CODE_SUBINDEX, self._eds_path),
            _slot(layouts[(False, 2)], FAULHABER_COMMAND, COMMAND_ARGUMENT_SUBINDEX, self._eds_path),
        )
        for transmit, index in ((False, CONTROLWORD), (True, STATUSWORD)):
            _slot(layouts[(transmit, 1)], index, 0, self._eds_path)

    def _start_polling(self, controllers: tuple[_Controller, ...]) -> None:
        for controller in controllers:
            rpdo = controller.node.rpdo[2]
            code_slot, argument_slot = controller.command_slots
            with controller.command_lock:
                rpdo[code_slot].raw = FaulhaberCommand.POS
                rpdo[argument_slot].raw = 0
                controller.query = bytes(rpdo.data)
            with controller.changed:
                controller.readback.clear()
                controller.polling = True
            if self._stepped:
                self._query_tick(controller, self._now_s())
        # The first readback is there when start() returns, so a reader never sees "no readback yet".
        for controller in controllers:
            self._wait(
                controller,
                lambda waited: waited.readback_count > 0,
                self._can.response_timeout_s,
                BringUpError,
                "answer to the position query (POS)",
            )

    # ------------------------------------------------------------------------------------------- cyclic work

    def _supervise(self) -> None:
        """Free-running: send what is due and judge the answers, until close()."""
        while not self._stop_supervisor.is_set():
            now_s = self._now_s()
            self._cycle(now_s)
            due_s = min(self._next_query_s, self._next_guard_s) - self._now_s()
            self._stop_supervisor.wait(min(max(0.0, due_s), _SUPERVISOR_TICK_S))

    def _cycle(self, now_s: float) -> tuple[bool, bool]:
        """The position queries and guard requests due at now_s, each judging the one before; (query, guard) due.

        A cycle that comes late sends once what is due, as frames lost on a busy bus would be, and the schedule
        restarts from now: the judgement is by requests sent, so lateness is never counted as silence.
        """
        query_due = now_s + _SCHEDULE_EPS_S >= self._next_query_s
        if query_due:
            self._next_query_s = _next_due(self._next_query_s, self._status_period_s, now_s)
        guard_due = now_s + _SCHEDULE_EPS_S >= self._next_guard_s
        if guard_due:
            self._next_guard_s = _next_due(self._next_guard_s, self._guard_s, now_s)
        for controller in self._controllers:
            if query_due and controller.polling:
                self._query_tick(controller, now_s)
            if guard_due and controller.guarding:
                self._guard_tick(controller, now_s)
        return query_due, guard_due

    def _query_tick(self, controller: _Controller, now_s: float) -> None:
        """Judge the last query and send the next; silence is not blamed on a controller while the bus is at fault."""
        with controller.changed:
            misses = controller.readback.judge_and_renew(now_s)
            since_s = controller.readback.first_missed_s
        if misses >= self._can.stale_periods and since_s is not None and not self._bus_faults:
            self._report(
                controller,
                _STALE_KEY,
                f"{controller.name}: no position readback for {misses} status periods in a row "
                f"(queries over the last {(now_s - since_s) * 1e3:.0f} ms)",
            )
        self._send_cyclic(controller.node.rpdo[2].cob_id, controller.query)

    def _guard_tick(self, controller: _Controller, now_s: float) -> None:
        with controller.changed:
            misses = controller.guard.judge_and_renew(now_s)
            since_s = controller.guard.first_missed_s
        if misses >= self._can.life_time_factor and since_s is not None and not self._bus_faults:
            self._report(
                controller,
                _GUARDING_KEY,
                f"{controller.name}: no answer to {misses} node-guarding requests in a row (sent over the last "
                f"{(now_s - since_s) * 1e3:.0f} ms; life time {self._can.guard_time_ms} ms x "
                f"{self._can.life_time_factor}): controller lost",
            )
        self._send_cyclic(0x700 + controller.node_id, b"", remote=True)

    def _send_cyclic(self, cob_id: int, data: bytes, remote: bool = False) -> None:
        """A cyclic frame; a failure is the bus's fault, reported, and the cycle goes on (it may recover)."""
        try:
            self._network.send_message(cob_id, data, remote=remote)
        except (can.CanError, RuntimeError) as error:
            self._bus_failure(f"sending 0x{cob_id:03X}", error)

    def step_to(self, t_s: float) -> None:
        """A stepped master's cyclic work up to instrument time t_s (see the module docstring).

        Sends the position queries (every status period) and guard requests (every guard time) that are due, each
        judging the answers to the one before, and waits for their answers. Call it at each status period; a call
        that skips periods sends what is due once. Does nothing before start() and after close().

        The wait is in wall time, up to can.response_timeout_s: on the in-process bus an answer takes well under a
        millisecond, but a loaded machine may not schedule the receiving threads for a while, and waiting keeps the
        run deterministic. A late answer only leaves that period's reading missing; a silent controller costs the
        wait at every period until it is reported lost or stale, and is not waited for after.
        """
        if not self._stepped:
            raise CanopenFault("step_to() drives a stepped master; this one runs on its own threads")
        if not self._cycling:
            return
        expected = []
        for controller in self._controllers:
            with controller.changed:
                expected.append((controller.readback_count, controller.guard_count))
        query_due, guard_due = self._cycle(t_s)
        deadline_s = time.monotonic() + self._can.response_timeout_s
        for controller, (readbacks, guard_answers) in zip(self._controllers, expected):
            silent = bool(controller.fault_keys & {_STALE_KEY, _GUARDING_KEY, _BUS_KEY})
            awaited_readbacks = readbacks + int(query_due and controller.polling)
            awaited_guards = guard_answers + int(guard_due and controller.guarding)
            if silent or (awaited_readbacks, awaited_guards) == (readbacks, guard_answers):
                continue
            if not self._await_answers(
                controller, awaited_readbacks, awaited_guards, max(0.0, deadline_s - time.monotonic())
            ):
                logger.warning(
                    "%s: no answer within %.3g s of wall time at instrument time %.3f s",
                    controller.name,
                    self._can.response_timeout_s,
                    t_s,
                )

    @staticmethod
    def _await_answers(controller: _Controller, readbacks: int, guard_answers: int, timeout_s: float) -> bool:
        """Whether the controller's readback and guard-answer counts reach these within timeout_s of wall time."""
        with controller.changed:
            return controller.changed.wait_for(
                lambda: controller.readback_count >= readbacks and controller.guard_count >= guard_answers, timeout_s
            )

    # ------------------------------------------------------------------------------------------ motor commands

    def power_on(self) -> None:
        """CiA 402 to Operation Enabled on both controllers: the motors then follow their analog inputs."""
        self._require_started()
        for controller in self._controllers:
            if controller.drive_state is DriveState.FAULT:
                raise CanopenFault(f"{controller.name}: drive is in FAULT: reset the fault before powering on")
            if controller.faults:
                raise CanopenFault(f"{controller.name}: {controller.faults[0]}: reset the fault before powering on")
        for controller in self._controllers:
            if controller.drive_state is not DriveState.OPERATION_ENABLED:
                controller.expect_enabled = False
                if controller.drive_state is DriveState.QUICK_STOP_ACTIVE:
                    self._controlword(controller, State402.CW_DISABLE_VOLTAGE)
                for controlword, state in (
                    (State402.CW_SHUTDOWN, DriveState.READY_TO_SWITCH_ON),
                    (State402.CW_SWITCH_ON, DriveState.SWITCHED_ON),
                    (State402.CW_OPERATION_ENABLED, DriveState.OPERATION_ENABLED),
                ):
                    self._controlword(controller, controlword)
                    self._wait_drive(controller, state, CanopenFault)
            controller.expect_enabled = True

    def power_off(self) -> None:
        """Both power stages off (Switch On Disabled; a drive in FAULT is off already and stays there).

        The command goes to both controllers before either is waited for, and every step is tried on both whatever
        the other did; then one CanopenFault names each drive that could not be confirmed off.
        """
        self._require_started()
        failures: list[str] = []
        for controller in self._controllers:
            controller.expect_enabled = False
            try:
                self._controlword(controller, State402.CW_DISABLE_VOLTAGE)
            except CanopenFault as error:
                failures.append(str(error))
        for controller in self._controllers:
            if controller.drive_state is not DriveState.FAULT:
                try:
                    self._wait_drive(controller, DriveState.SWITCH_ON_DISABLED, CanopenFault)
                except CanopenFault as error:
                    failures.append(str(error))
        if failures:
            raise CanopenFault("; ".join(failures))

    def reset_fault(self) -> None:
        """Fault reset on any drive in FAULT (it ends in Switch On Disabled: power_on() again) and clear the latched
        causes (also those measured_deg() has not raised yet); a cause still present is reported anew. A controller
        that rebooted is brought up again first (its configuration was lost with the reboot)."""
        self._require_started()
        with self._undelivered_lock:
            self._undelivered.clear()
            self._bus_faults.clear()
        rebooted = tuple(controller for controller in self._controllers if controller.rebooted)
        for controller in self._controllers:
            with controller.changed:
                controller.faults.clear()
                controller.fault_keys.clear()
                controller.readback.clear()  # silence counted before the reset is not held against the new start
                controller.guard.clear()
        for controller in rebooted:
            controller.expect_enabled = False
            self._bring_up(controller)
        if rebooted:
            self._start_polling(rebooted)
        for controller in self._controllers:
            if controller.drive_state is DriveState.FAULT:
                controller.expect_enabled = False
                self._fault_reset(controller, CanopenFault)

    def home(self) -> None:
        """HO on both controllers: the present position becomes 0. Call it with the mechanism at its centre.

        Refused while a drive is enabled: in analog positioning the target is relative to home, so homing an
        enabled axis whose analog input is not at 0 V would make it jump.
        """
        self._require_started()
        for controller in self._controllers:
            if controller.drive_state in (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE):
                raise CanopenFault(
                    f"{controller.name}: power off before homing (drive is {controller.drive_state.value})"
                )
        for controller in self._controllers:
            self._command(controller, FaulhaberCommand.HO, 0, CanopenFault)

    def command(self, axis: int, command: FaulhaberCommand, argument: int = 0) -> int:
        """Send one FAULHABER command to the controller of axis 0 (x) or 1 (y), for diagnostics; returns its value."""
        self._require_started()
        if axis not in (0, 1):
            raise ValueError(f"axis must be 0 (x) or 1 (y), not {axis}")
        return self._command(self._controllers[axis], command, argument, CanopenFault).value

    def _require_started(self) -> None:
        if not self._started or self._network.bus is None:
            raise CanopenFault("the CANopen master is not started")

    def _controlword(self, controller: _Controller, controlword: int) -> None:
        rpdo = controller.node.rpdo[1]
        with controller.controlword_lock:
            rpdo[0].raw = controlword
            self._send_checked(controller, f"controlword 0x{controlword:04X}", rpdo.transmit)

    def _send_checked(self, controller: _Controller, what: str, send: Callable[[], None]) -> None:
        """One frame the caller relies on: a send failure is reported as the bus's and raised as a CanopenFault."""
        try:
            send()
        except (can.CanError, RuntimeError) as error:
            raise CanopenFault(self._bus_failure(f"{controller.name}: {what}", error)) from None

    def _fault_reset(self, controller: _Controller, error: type[CanopenFault]) -> None:
        self._controlword(controller, State402.CW_DISABLE_VOLTAGE)
        self._controlword(controller, State402.CW_SWITCH_ON_DISABLED)  # bit 7 rising: fault reset
        self._wait_drive(controller, DriveState.SWITCH_ON_DISABLED, error)

    def _command(
        self, controller: _Controller, command: FaulhaberCommand, argument: int, error: type[CanopenFault]
    ) -> CommandResult:
        rpdo = controller.node.rpdo[2]
        code_slot, argument_slot = controller.command_slots
        with controller.command_lock:
            with controller.changed:
                controller.pending_command = int(command)
                controller.answer = None
            rpdo[code_slot].raw = command
            rpdo[argument_slot].raw = argument
            self._send_checked(controller, f"{command.name} {argument}", rpdo.transmit)
            try:
                answer = self._wait(
                    controller,
                    lambda waited: waited.answer,
                    self._can.response_timeout_s,
                    error,
                    f"an answer to {command.name} {argument}",
                )
            finally:
                with controller.changed:
                    controller.pending_command = None
        if not answer.ok:
            raise error(f"{controller.name}: {command.name} {argument} refused: {answer.describe_status()}")
        return answer

    def _wait(
        self,
        controller: _Controller,
        predicate: Callable[[_Controller], T | None],
        timeout_s: float,
        error: type[CanopenFault],
        what: str,
    ) -> T:
        """predicate(controller)'s first true value, waited for up to timeout_s; error naming what otherwise."""
        with controller.changed:
            result = controller.changed.wait_for(lambda: predicate(controller), timeout_s)
        if not result:
            raise error(f"{controller.name}: no {what} within {timeout_s:.3g} s")
        return result

    def _wait_drive(self, controller: _Controller, state: DriveState, error: type[CanopenFault]) -> None:
        timeout_s = self._can.response_timeout_s
        with controller.changed:
            reached = controller.changed.wait_for(lambda: controller.drive_state is state, timeout_s)
            statusword = controller.statusword
        if not reached:
            seen = controller.drive_state.value if controller.drive_state else "an undefined state"
            raise error(
                f"{controller.name}: drive did not reach {state.value} within {timeout_s:.3g} s "
                f"(statusword 0x{statusword or 0:04X}: {seen})"
            )

    # -------------------------------------------------------------------------------------------------- readback

    def measured_deg(self) -> tuple[float, float]:
        """Output-shaft angles from the latest position answers.

        Raises each fault the supervision reported once, in order (ControllerFault; ReadbackStaleError for a
        stale readback), and ReadbackStaleError while there is no readback yet. The age is judged by the
        supervision, on its schedule, not by the reader.
        """
        with self._undelivered_lock:
            undelivered = self._undelivered.pop(0) if self._undelivered else None
        if undelivered is not None:
            key, cause = undelivered
            raise (ReadbackStaleError if key == _STALE_KEY else ControllerFault)(cause)
        angles = []
        for controller in self._controllers:
            sample = controller.position
            if sample is None:
                raise ReadbackStaleError(f"{controller.name}: no position readback yet")
            angles.append(sample[0] * self._deg_per_increment)
        return angles[0], angles[1]

    def state(self) -> tuple[ControllerState, ControllerState]:
        now_s = self._now_s()
        snapshots = []
        for controller in self._controllers:
            with controller.changed:
                sample = controller.position
                drive_state = controller.drive_state
                snapshots.append(
                    ControllerState(
                        node_id=controller.node_id,
                        axis="xy"[controller.axis],
                        nmt_state=controller.node.nmt.state,
                        drive_state=drive_state.value if drive_state else "UNKNOWN",
                        statusword=controller.statusword,
                        position_increments=sample[0] if sample else None,
                        readback_age_s=now_s - sample[1] if sample else None,
                        readback_count=controller.readback_count,
                        power_requested=controller.expect_enabled,
                        identity=controller.identity,
                        faults=tuple(controller.faults),
                    )
                )
        return snapshots[0], snapshots[1]

    # ------------------------------------------------------------------------------- notifier-thread callbacks

    def _report(self, controller: _Controller, key: str, cause: str) -> None:
        with controller.changed:
            if key in controller.fault_keys:
                return
            controller.fault_keys.add(key)
            controller.faults.append(cause)
        self._deliver(key, cause)

    def _deliver(self, key: str, cause: str) -> None:
        with self._undelivered_lock:
            self._undelivered.append((key, cause))
        logger.error("%s", cause)
        if self.on_fault is not None:
            try:
                self.on_fault(cause)
            except Exception:
                logger.exception("the fault handler failed on: %s", cause)

    def _bus_failure(self, what: str, error: Exception) -> str:
        """A send that failed: the bus's fault, reported once until reset_fault(); the cause, for raising."""
        cause = f"CAN bus: send failed ({error})"
        self._report_bus(cause)
        return f"{cause}: {what}"

    def _report_bus(self, cause: str) -> None:
        with self._undelivered_lock:
            if self._bus_faults:
                return
            self._bus_faults.append(cause)
        for controller in self._controllers:
            with controller.changed:
                controller.fault_keys.add(_BUS_KEY)
                controller.faults.append(cause)
        self._deliver(_BUS_KEY, cause)

    def _on_error_frame(self, msg: can.Message) -> None:
        self._report_bus(f"CAN bus: error frame ({describe_error_frame(msg)})")

    def _on_guard_answer(self, controller: _Controller, data: bytearray) -> None:
        state_code, toggle = data[0] & 0x7F, data[0] >> 7
        if state_code == _BOOTUP_CODE:
            controller.booted.set()
            if controller.expect_operational:
                with controller.changed:
                    controller.rebooted = True
                    controller.expect_enabled = False
                    controller.polling = False
                self._report(
                    controller,
                    _BOOTUP_KEY,
                    f"{controller.name}: the motor controller rebooted (boot-up message) and lost its configuration",
                )
            return
        with controller.changed:
            controller.guard_count += 1
            controller.guard.answered = True
            controller.guard_state_code = state_code
            toggle_ok = controller.expected_toggle is None or toggle == controller.expected_toggle
            controller.expected_toggle = toggle ^ 1
            controller.changed.notify_all()
        if not toggle_ok:
            self._report(
                controller,
                "toggle",
                f"{controller.name}: node-guarding toggle bit did not alternate (an answer was lost or repeated)",
            )
        if controller.expect_operational and state_code != _OPERATIONAL_CODE:
            state = NMT_STATES.get(state_code, f"state {state_code}")
            self._report(controller, "nmt", f"{controller.name}: controller reports NMT {state}, expected OPERATIONAL")

    def _on_statusword(self, controller: _Controller, pdo: PdoMap) -> None:
        with controller.changed:
            controller.statusword = integer_value(pdo[0])
            drive_state = controller.drive_state
            controller.changed.notify_all()
        if controller.expect_enabled and drive_state is not DriveState.OPERATION_ENABLED:
            seen = drive_state.value if drive_state else f"statusword 0x{controller.statusword:04X}"
            self._report(controller, "drive", f"{controller.name}: drive left Operation Enabled ({seen})")

    def _on_result(self, controller: _Controller, pdo: PdoMap) -> None:
        echo, value, status = controller.result_slots
        result = CommandResult(
            command=integer_value(pdo[echo]), value=integer_value(pdo[value]), status=integer_value(pdo[status])
        )
        with controller.changed:
            if result.command == FaulhaberCommand.POS and result.ok:
                controller.position = (result.value, self._now_s())
                controller.readback_count += 1
                controller.readback.answered = True
                controller.changed.notify_all()
            if result.command == controller.pending_command:
                controller.answer = result
                controller.changed.notify_all()
            elif result.command != FaulhaberCommand.POS:
                logger.warning("%s: unexpected answer to %s", controller.name, command_name(result.command))

    def _on_emcy(self, controller: _Controller, emcy: EmcyError) -> None:
        """Report the error and switch that drive off now (fault policy): its fault switches may leave it enabled."""
        if emcy.code & 0xFF00 == 0:
            logger.info("%s: EMCY error reset", controller.name)
            return
        controller.expect_enabled = False
        meaning = EMCY_MEANINGS.get(emcy.code, emcy.get_desc() or "unknown error")
        self._report(
            controller,
            f"emcy {emcy.code:04X}",
            f"{controller.name}: EMCY 0x{emcy.code:04X} {meaning} (error register 0x{emcy.register:02X})",
        )
        try:
            self._controlword(controller, State402.CW_DISABLE_VOLTAGE)
        except CanopenFault as error:
            logger.error("%s: could not switch the drive off after its EMCY: %s", controller.name, error)


def _next_due(due_s: float, period_s: float, now_s: float) -> float:
    """The due time after due_s; from now_s if the schedule fell more than a period behind."""
    due_s += period_s
    return due_s if due_s + _SCHEDULE_EPS_S > now_s else now_s + period_s


def _slot(layout: PdoLayout, index: int, subindex: int, eds_path: Path) -> int:
    """The position of (index, subindex) in the PDO; BringUpError naming the EDS if it does not map it."""
    for k, (mapped_index, mapped_subindex, _bits) in enumerate(layout.entries):
        if (mapped_index, mapped_subindex) == (index, subindex):
            return k
    raise BringUpError(
        f"EDS {eds_path}: {layout.name} does not map 0x{index:04X}:{subindex:02X}, which endoscan relies on"
    )


def _describe_map(entries: tuple[tuple[int, int, int], ...]) -> str:
    return "(" + ", ".join(f"0x{index:04X}:{subindex:02X} {bits} bit" for index, subindex, bits in entries) + ")"
