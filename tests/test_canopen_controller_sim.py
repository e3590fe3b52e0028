"""The simulated Faulhaber CF controller seen from a bare canopen RemoteNode (no endoscan master), and its tables;
the EDS the master and the simulation load."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import canopen
import pytest
from canopen.profiles.p402 import State402

from drivers.canopen.cia402 import (
    ControlCommand,
    DriveState,
    decode_controlword,
    state_from_statusword,
    statusword_for,
)
from drivers.canopen.config import CanConfig
from drivers.canopen.faulhaber_protocol import CommandStatus, FaulhaberCommand, analog_limit_increments
from drivers.canopen.object_dictionary import (
    ERROR_REGISTER,
    FAULT_CONFIGURATION,
    FAULT_SWITCHES_SUBINDEX,
    GUARD_TIME,
    LIFE_TIME_FACTOR,
    MODES_OF_OPERATION,
    POSITION_ACTUAL,
    SHIPPED_EDS,
    STATUSWORD,
    VELOCITY_ACTUAL,
    EdsError,
    load_object_dictionary,
    pdo_layouts,
)
from drivers.sim.canopen.faulhaber_sim import FaulhaberControllerSim, error_register_for
from drivers.sim.config import MechanicsSimConfig
from drivers.sim.mechanics import ServoAxes
from drivers.sim.servo_channel import ServoAxesDrive
from endoscan.configuration import parse_config
from engine.clock import VirtualClock
from engine.config import ActuatorConfig, ConfigError, InstrumentConfig

canopen.Network.NOTIFIER_SHUTDOWN_TIMEOUT = 0

NODE_ID = 5
TIMEOUT_S = 1.0


class Bench:
    """One simulated controller and a bare canopen master on their own virtual channel."""

    def __init__(self, now_s: Callable[[], float] | None = None, stepped: bool = False) -> None:
        channel = f"sim-test-{uuid.uuid4().hex}"
        config = InstrumentConfig()
        self.axes = ServoAxes(config.actuator, MechanicsSimConfig())
        self.drive = ServoAxesDrive(self.axes, config.actuator)
        self.controller = FaulhaberControllerSim(
            NODE_ID, self.drive.channel(0), channel=channel, now_s=now_s, stepped=stepped
        )
        self.network = canopen.Network()
        self.node = self.network.add_node(NODE_ID, load_object_dictionary(NODE_ID))
        self.node.sdo.RESPONSE_TIMEOUT = TIMEOUT_S
        self.guard_answers: list[int] = []
        self.booted = threading.Event()
        self.answered = threading.Condition()
        self.network.subscribe(0x700 + NODE_ID, self._on_0x700)
        self.network.connect(interface="virtual", channel=channel)
        self.node.rpdo.read(from_od=True)
        self.node.tpdo.read(from_od=True)

    def _on_0x700(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self.answered:
            if data[0] == 0:
                self.booted.set()
            else:
                self.guard_answers.append(data[0])
            self.answered.notify_all()

    def guard(self) -> int:
        """One node-guarding request; the answer byte (state and toggle bit)."""
        with self.answered:
            count = len(self.guard_answers)
            self.network.send_message(0x700 + NODE_ID, b"", remote=True)
            assert self.answered.wait_for(lambda: len(self.guard_answers) > count, TIMEOUT_S)
            return self.guard_answers[-1]

    def operational(self) -> None:
        self.node.nmt.send_command(0x01)
        assert self.guard() & 0x7F == 5

    def controlword(self, value: int) -> DriveState:
        """Send the controlword by RxPDO1; the SDO read behind it sees its effect (frames are processed in order)."""
        self.node.rpdo[1][0].raw = value
        self.node.rpdo[1].transmit()
        return state_from_statusword(self.node.sdo[STATUSWORD].raw)

    def command(self, code: int, argument: int = 0) -> tuple[int, int, int]:
        answer = self.node.tpdo[2]
        self.node.rpdo[2][0].raw = code
        self.node.rpdo[2][1].raw = argument
        self.node.rpdo[2].transmit()
        assert answer.wait_for_reception(TIMEOUT_S) is not None
        return answer[0].raw, answer[1].raw, answer[2].raw

    def close(self) -> None:
        self.network.disconnect()
        self.controller.close()


@pytest.fixture
def bench() -> Iterator[Bench]:
    rig = Bench()
    rig.controller.start()
    assert rig.booted.wait(TIMEOUT_S), "no boot-up message at power-up"
    yield rig
    rig.close()


def test_boot_up_on_power_up_and_again_on_reset_communication(bench: Bench) -> None:
    assert bench.controller.nmt_state == "PRE-OPERATIONAL"
    bench.operational()
    bench.booted.clear()
    bench.node.nmt.send_command(0x82)
    assert bench.booted.wait(TIMEOUT_S)
    assert bench.guard() & 0x7F == 127


def test_node_guarding_answers_carry_the_nmt_state_and_an_alternating_toggle_bit(bench: Bench) -> None:
    assert [bench.guard() for _ in range(3)] == [0x7F, 0xFF, 0x7F]
    bench.node.nmt.send_command(0x02)
    assert bench.guard() == 0x84
    bench.node.nmt.send_command(0x01)
    assert bench.guard() == 0x05


def test_life_guarding_faults_the_drive_when_the_master_stops_guarding(bench: Bench) -> None:
    bench.node.sdo[GUARD_TIME].raw = 20
    bench.node.sdo[LIFE_TIME_FACTOR].raw = 2
    bench.node.sdo[FAULT_CONFIGURATION][FAULT_SWITCHES_SUBINDEX].raw = 0xFFFF
    bench.operational()
    assert bench.controller.drive_state is DriveState.SWITCH_ON_DISABLED
    emcy = bench.node.emcy.wait(0x8130, timeout=TIMEOUT_S)
    assert emcy is not None
    assert bench.controller.drive_state is DriveState.FAULT
    assert bench.node.sdo[ERROR_REGISTER].raw == 0x11  # generic + communication


def test_a_stepped_controller_judges_life_guarding_in_the_time_it_is_stepped_in() -> None:
    """Stepped (the simulated world on a VirtualClock), no timer runs: hours of wall time mean nothing, instrument
    time past guard time x life time factor since the last guard request faults the drive."""
    clock = VirtualClock()
    rig = Bench(now_s=clock.now_s, stepped=True)
    try:
        rig.controller.start()
        assert rig.booted.wait(TIMEOUT_S)
        rig.node.sdo[GUARD_TIME].raw = 20
        rig.node.sdo[LIFE_TIME_FACTOR].raw = 2
        rig.node.sdo[FAULT_CONFIGURATION][FAULT_SWITCHES_SUBINDEX].raw = 1
        rig.operational()  # one guard request, at instrument time 0
        time.sleep(0.1)  # far past the 40 ms life time in wall time
        clock.advance(0.04)
        rig.controller.tick(clock.now_s())
        assert rig.controller.drive_state is DriveState.SWITCH_ON_DISABLED
        clock.advance(0.001)
        rig.controller.tick(clock.now_s())
        assert rig.node.emcy.wait(0x8130, timeout=TIMEOUT_S) is not None
        assert rig.controller.drive_state is DriveState.FAULT
    finally:
        rig.close()


def test_a_free_running_controller_refuses_to_be_stepped(bench: Bench) -> None:
    with pytest.raises(RuntimeError, match="node 5: tick\\(\\) drives a stepped controller"):
        bench.controller.tick(0.0)


def test_cia402_state_machine_follows_the_controlword_only_when_operational(bench: Bench) -> None:
    assert bench.controlword(State402.CW_SHUTDOWN) is DriveState.SWITCH_ON_DISABLED  # pre-operational: PDO ignored
    bench.operational()
    assert bench.controlword(State402.CW_SHUTDOWN) is DriveState.READY_TO_SWITCH_ON
    assert bench.controlword(State402.CW_SWITCH_ON) is DriveState.SWITCHED_ON
    assert bench.controlword(State402.CW_OPERATION_ENABLED) is DriveState.OPERATION_ENABLED
    assert bench.controlword(State402.CW_QUICK_STOP) is DriveState.QUICK_STOP_ACTIVE
    assert bench.controlword(State402.CW_OPERATION_ENABLED) is DriveState.OPERATION_ENABLED
    assert bench.controlword(State402.CW_DISABLE_VOLTAGE) is DriveState.SWITCH_ON_DISABLED


def test_with_the_default_fault_switches_an_error_sends_an_emcy_and_leaves_the_drive_enabled(bench: Bench) -> None:
    assert bench.node.sdo[FAULT_CONFIGURATION][FAULT_SWITCHES_SUBINDEX].raw == 0
    bench.operational()
    assert bench.controlword(State402.CW_SHUTDOWN) is DriveState.READY_TO_SWITCH_ON
    assert bench.controlword(State402.CW_OPERATION_ENABLED) is DriveState.OPERATION_ENABLED
    bench.controller.inject_fault(0x2310)
    assert bench.node.emcy.wait(0x2310, timeout=TIMEOUT_S) is not None
    assert bench.controller.drive_state is DriveState.OPERATION_ENABLED


def test_fault_reset_needs_a_rising_edge_of_bit_7(bench: Bench) -> None:
    bench.node.sdo[FAULT_CONFIGURATION][FAULT_SWITCHES_SUBINDEX].raw = 0xFFFF
    bench.operational()
    bench.controller.inject_fault(0x4310)
    assert bench.node.emcy.wait(0x4310, timeout=TIMEOUT_S) is not None
    assert bench.node.sdo[ERROR_REGISTER].raw == 0x09  # generic + temperature
    assert bench.controlword(State402.CW_SHUTDOWN) is DriveState.FAULT
    assert bench.controlword(State402.CW_SWITCH_ON_DISABLED) is DriveState.SWITCH_ON_DISABLED
    assert bench.node.sdo[ERROR_REGISTER].raw == 0
    assert bench.node.emcy.active == []


def test_the_motor_is_driven_only_when_enabled_in_analog_positioning(bench: Bench) -> None:
    bench.drive.channel(1).set_powered(True)  # the other axis's controller is driving already
    bench.operational()
    assert bench.command(FaulhaberCommand.EN) == (FaulhaberCommand.EN, 0, CommandStatus.OK)
    assert bench.controller.drive_state is DriveState.OPERATION_ENABLED
    assert not bench.axes.enabled  # enabled, but the set-value source is still digital
    limit = analog_limit_increments(ActuatorConfig())
    for code, argument in (
        (FaulhaberCommand.SOR, 1),
        (FaulhaberCommand.LL, limit),
        (FaulhaberCommand.LL, -limit),
        (FaulhaberCommand.APCMOD, 0),
    ):
        assert bench.command(code, argument) == (code, 0, CommandStatus.OK)
    assert bench.axes.enabled
    bench.axes.set_volts(-4.0, 0.0)
    assert bench.controller.target_increments == -20_000
    assert bench.command(FaulhaberCommand.CONTMOD)[2] == CommandStatus.OK
    assert not bench.axes.enabled
    assert bench.command(FaulhaberCommand.APCMOD)[2] == CommandStatus.OK
    assert bench.axes.enabled
    assert bench.command(FaulhaberCommand.DI)[2] == CommandStatus.OK
    assert not bench.axes.enabled


def test_faulhaber_channel_refuses_unknown_codes_and_bad_arguments(bench: Bench) -> None:
    bench.operational()
    assert bench.command(0xEE) == (0xEE, 0, CommandStatus.UNKNOWN_COMMAND)
    assert bench.command(FaulhaberCommand.SOR, 9)[2] == CommandStatus.INVALID_PARAMETER
    assert bench.command(FaulhaberCommand.LL, 0)[2] == CommandStatus.INVALID_PARAMETER
    bench.node.sdo[FAULT_CONFIGURATION][FAULT_SWITCHES_SUBINDEX].raw = 0xFFFF
    bench.controller.inject_fault(0x2310)
    assert bench.command(FaulhaberCommand.EN)[2] == CommandStatus.NOT_AVAILABLE


def test_homing_and_position_query(bench: Bench) -> None:
    bench.operational()
    bench.axes.angle_deg[0] = 1.5
    increments_per_deg = 3000 * 256 / 360
    assert bench.command(FaulhaberCommand.POS)[1] == round(1.5 * increments_per_deg)
    assert bench.command(FaulhaberCommand.HO, 100)[2] == CommandStatus.OK
    assert bench.command(FaulhaberCommand.POS)[1] == 100


def test_velocity_is_reported_in_motor_rpm(bench: Bench) -> None:
    bench.operational()
    bench.axes.velocity_deg_s[0] = 36.0  # output shaft; x 256 gear = 25.6 motor rev/s
    assert bench.command(FaulhaberCommand.GN)[1] == 1536
    assert bench.node.sdo[VELOCITY_ACTUAL].raw == 1536


def test_nmt_reset_node_restores_the_drive_to_its_power_up_settings(bench: Bench) -> None:
    bench.operational()
    bench.axes.angle_deg[0] = 0.5
    assert bench.command(FaulhaberCommand.SOR, 1)[2] == CommandStatus.OK
    assert bench.command(FaulhaberCommand.HO)[2] == CommandStatus.OK
    assert bench.command(FaulhaberCommand.EN)[2] == CommandStatus.OK
    bench.node.sdo[FAULT_CONFIGURATION][FAULT_SWITCHES_SUBINDEX].raw = 0xFFFF
    assert bench.controller.drive_state is DriveState.OPERATION_ENABLED
    bench.booted.clear()
    bench.node.nmt.send_command(0x81)
    assert bench.booted.wait(TIMEOUT_S)
    assert bench.controller.nmt_state == "PRE-OPERATIONAL"
    assert bench.controller.drive_state is DriveState.SWITCH_ON_DISABLED
    assert bench.node.sdo[POSITION_ACTUAL].raw == round(0.5 * 3000 * 256 / 360)
    assert bench.node.sdo[FAULT_CONFIGURATION][FAULT_SWITCHES_SUBINDEX].raw == 0
    bench.operational()
    assert bench.command(FaulhaberCommand.POS)[1] == round(0.5 * 3000 * 256 / 360)


def test_modes_of_operation_outside_the_supported_set_are_refused(bench: Bench) -> None:
    bench.node.sdo[MODES_OF_OPERATION].raw = 1
    with pytest.raises(canopen.SdoAbortedError) as refused:
        bench.node.sdo[MODES_OF_OPERATION].raw = 8
    assert refused.value.code == 0x06090030
    assert bench.node.sdo[MODES_OF_OPERATION].raw == 1


def test_the_shipped_eds_has_node_guarding_no_heartbeat_and_the_cf_pdo_maps() -> None:
    od = load_object_dictionary(3)
    assert GUARD_TIME in od and LIFE_TIME_FACTOR in od and 0x1017 not in od
    assert od[0x1800][1].default == 0x183 and od[0x1401][1].default == 0x303
    layouts = {layout.name: layout for layout in pdo_layouts(od)}
    assert layouts["TxPDO2"].entries == ((0x2301, 1, 8), (0x2302, 1, 32), (0x2302, 2, 8))
    assert layouts["RxPDO2"].entries == ((0x2301, 1, 8), (0x2301, 2, 32))
    assert layouts["TxPDO1"].entries == ((0x6041, 0, 16),) and layouts["RxPDO1"].entries == ((0x6040, 0, 16),)
    assert od[0x2302][1].data_type == 0x0004 and od[0x2302][2].data_type == 0x0002  # INTEGER32, INTEGER8
    assert od[0x1A01][1].access_type == "const"  # fixed maps
    assert od[FAULT_CONFIGURATION][FAULT_SWITCHES_SUBINDEX].default == 0
    with pytest.raises(ValueError, match="node id must be 1..127, not 0"):
        load_object_dictionary(0)


def test_a_bad_eds_path_or_file_is_a_config_error_naming_it(tmp_path: Path) -> None:
    missing = tmp_path / "vendor.eds"
    with pytest.raises(ConfigError, match=f"can.eds_file: Value error, EDS file {missing}: no such file"):
        parse_config({"can": {"eds_file": str(missing)}})
    broken = tmp_path / "broken.eds"
    broken.write_text("[1000]\nParameterName=Device type\nObjectType=0x7\nDataType=nonsense\n")
    with pytest.raises(ConfigError, match=f"EDS file {broken}: cannot be parsed"):
        parse_config({"can": {"eds_file": str(broken)}})
    incomplete = tmp_path / "incomplete.eds"
    incomplete.write_text(SHIPPED_EDS.read_text().replace("[2320sub3]", "[2320sub9]"))
    with pytest.raises(EdsError, match=f"EDS file {incomplete}: object 0x2320:03 is missing"):
        load_object_dictionary(1, incomplete)
    assert CanConfig(eds_file=SHIPPED_EDS).eds_file == SHIPPED_EDS


@pytest.mark.parametrize("state", list(DriveState))
def test_statusword_round_trips_every_drive_state(state: DriveState) -> None:
    assert state_from_statusword(statusword_for(state)) is state


def test_controlword_decoding_follows_cia402() -> None:
    assert decode_controlword(State402.CW_SHUTDOWN) is ControlCommand.SHUTDOWN
    assert decode_controlword(State402.CW_SWITCH_ON) is ControlCommand.SWITCH_ON
    assert decode_controlword(State402.CW_OPERATION_ENABLED) is ControlCommand.ENABLE_OPERATION
    assert decode_controlword(State402.CW_QUICK_STOP) is ControlCommand.QUICK_STOP
    assert decode_controlword(0x000D) is ControlCommand.DISABLE_VOLTAGE  # bit 1 low wins
    with pytest.raises(ValueError, match="0x0001 encodes no CiA 402 state"):
        state_from_statusword(0x0001)


def test_error_register_classes_and_analog_limit() -> None:
    assert error_register_for(0x2310) == 0x03
    assert error_register_for(0x8611) == 0x21
    assert analog_limit_increments(ActuatorConfig()) == 50_000
    assert analog_limit_increments(ActuatorConfig(increments_range=40_000, voltage_range_v=10.0)) == 40_000
