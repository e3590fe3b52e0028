"""The CANopen master against two simulated Faulhaber controllers on a python-can virtual bus (real canopen stack)."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest

from drivers.canopen.cia402 import DriveState
from drivers.canopen.config import CanConfig
from drivers.canopen.faulhaber_master import BringUpError, CanopenFault, FaulhaberMotors, ReadbackStaleError
from drivers.canopen.faulhaber_protocol import FaulhaberCommand
from drivers.canopen.object_dictionary import FAULHABER_VENDOR_ID
from drivers.sim.canopen.sim_bus import SimCanopenMotors
from drivers.sim.mechanics import ServoAxes
from drivers.sim.servo_channel import ServoAxesDrive
from endoscan.configuration import EndoscanConfig, load_config, parse_config
from engine.clock import VirtualClock
from engine.config import ConfigError
from waiting import wait_until

canopen.Network.NOTIFIER_SHUTDOWN_TIMEOUT = 0

PHYSICS_DT_S = 0.0005


def fast_config(**can: object) -> EndoscanConfig:
    return parse_config({"can": {"response_timeout_s": 0.3, "bootup_timeout_s": 1.0, **can}})


class Rig:
    """Simulated axes, the two controllers and the master, with the faults the master reports (time, cause)."""

    def __init__(self, config: EndoscanConfig, log_file: Path | None = None) -> None:
        self.config = config
        self.axes = ServoAxes(config.actuator, config.simulation.mechanics)
        self.faults: queue.Queue[tuple[float, str]] = queue.Queue()
        self.motors = SimCanopenMotors(
            ServoAxesDrive(self.axes, config.actuator),
            config,
            config.can,
            on_fault=lambda cause: self.faults.put((time.monotonic(), cause)),
            log_file=log_file,
        )

    @property
    def master(self) -> FaulhaberMotors:
        return self.motors.master

    def run_physics(self, duration_s: float) -> None:
        for _ in range(round(duration_s / PHYSICS_DT_S)):
            self.axes.step(PHYSICS_DT_S)

    def fault_matching(self, text: str, timeout_s: float = 1.0) -> tuple[float, str]:
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                t_s, cause = self.faults.get(timeout=remaining)
            except queue.Empty:
                break
            if text in cause:
                return t_s, cause
        raise AssertionError(f"no fault mentioning {text!r} within {timeout_s} s")


@pytest.fixture
def rig() -> Iterator[Rig]:
    bench = Rig(fast_config())
    bench.motors.start()
    yield bench
    bench.motors.close()


def test_bring_up_reaches_nmt_operational_and_operation_enabled_with_identity_read_back(rig: Rig) -> None:
    for state in rig.master.state():
        assert state.nmt_state == "OPERATIONAL"
        assert state.drive_state == DriveState.SWITCH_ON_DISABLED.value
    rig.master.power_on()
    x, y = rig.master.state()
    for state, node_id in ((x, 1), (y, 2)):
        assert state.node_id == node_id
        assert state.nmt_state == "OPERATIONAL"
        assert state.drive_state == DriveState.OPERATION_ENABLED.value
        assert state.power_requested
        assert state.faults == ()
        assert state.identity.device_name == "MCBL 3002 S CF"
        assert state.identity.vendor_id == FAULHABER_VENDOR_ID
        assert state.identity.device_type & 0xFFFF == 402
    assert x.identity.serial_number != y.identity.serial_number
    assert rig.master.measured_deg() == (0.0, 0.0)
    assert rig.faults.empty()


def test_power_off_returns_both_drives_to_switch_on_disabled(rig: Rig) -> None:
    rig.master.power_on()
    assert rig.axes.enabled
    rig.master.power_off()
    assert [state.drive_state for state in rig.master.state()] == [DriveState.SWITCH_ON_DISABLED.value] * 2
    assert not rig.axes.enabled
    assert rig.faults.empty()


def test_analog_set_values_move_the_motors_only_in_operation_enabled(rig: Rig) -> None:
    deg_per_v = rig.config.actuator.deg_per_v
    rig.axes.set_volts(2.0, -1.0)
    rig.run_physics(0.5)
    assert list(rig.axes.angle_deg) == [0.0, 0.0]
    time.sleep(0.02)  # four status periods for a readback that moved to arrive: it must not have
    assert rig.master.measured_deg() == (0.0, 0.0)
    assert [controller.target_increments for controller in rig.motors.controllers] == [10_000, -5_000]

    rig.master.power_on()
    rig.run_physics(0.5)
    expected = rig.axes.measured_deg()
    assert expected == pytest.approx((2.0 * deg_per_v, -1.0 * deg_per_v), abs=1e-3)
    wait_until(
        lambda: rig.master.measured_deg() == pytest.approx(expected, abs=1e-9),
        1.0,
        "the readback reporting the axes' new angles",
    )


def test_injected_fault_is_reported_and_cleared_by_fault_reset(rig: Rig) -> None:
    rig.master.power_on()
    rig.motors.controllers[0].inject_fault(0x2310)
    _, cause = rig.fault_matching("EMCY 0x2310")
    assert cause.startswith("node 1 (x axis)") and "over-current" in cause
    # The fault switches the master set at bring-up put the drive in FAULT; the other drive holds, enabled.
    wait_until(lambda: rig.master.state()[0].drive_state == DriveState.FAULT.value, 1.0, "the x drive in FAULT")
    assert rig.master.state()[1].drive_state == DriveState.OPERATION_ENABLED.value
    assert not rig.axes.enabled
    with pytest.raises(CanopenFault, match="reset the fault"):
        rig.master.power_on()

    rig.master.reset_fault()
    x, y = rig.master.state()
    assert x.drive_state == DriveState.SWITCH_ON_DISABLED.value and x.faults == ()
    rig.master.power_on()
    assert rig.axes.enabled


def test_emcy_mid_run_calls_on_fault_and_stops_the_motion(rig: Rig) -> None:
    rig.master.power_on()
    rig.axes.set_volts(3.0, 3.0)
    rig.run_physics(0.005)
    rig.motors.controllers[1].inject_fault(0x8611)
    _, cause = rig.fault_matching("EMCY 0x8611")
    assert cause.startswith("node 2 (y axis)") and "following error" in cause
    stopped_at = rig.axes.angle_deg.copy()
    rig.run_physics(0.2)
    assert list(rig.axes.angle_deg) == list(stopped_at)
    assert 0.0 < stopped_at[0] < 3.0 * rig.config.actuator.deg_per_v


def test_a_silent_controller_is_detected_by_node_guarding_after_its_life_time_factor_of_requests(rig: Rig) -> None:
    rig.master.power_on()
    can_config = rig.config.can
    rig.motors.controllers[1].go_silent()
    _, stale = rig.fault_matching("no position readback", timeout_s=5.0)
    _, lost = rig.fault_matching("node-guarding requests in a row", timeout_s=5.0)
    assert stale.startswith("node 2 (y axis)") and f"for {can_config.stale_periods} status periods in a row" in stale
    assert lost.startswith("node 2 (y axis)") and "controller lost" in lost
    assert f"no answer to {can_config.life_time_factor} node-guarding requests" in lost
    with pytest.raises(ReadbackStaleError, match="node 2"):
        rig.master.measured_deg()
    assert rig.master.state()[0].faults == ()


def test_status_readback_runs_at_the_configured_rate(rig: Rig) -> None:
    before = [state.readback_count for state in rig.master.state()]
    started = time.monotonic()
    time.sleep(1.0)  # the measurement window
    elapsed_s = time.monotonic() - started
    after = [state.readback_count for state in rig.master.state()]
    for n0, n1 in zip(before, after):
        assert (n1 - n0) / elapsed_s == pytest.approx(rig.config.rates.can_status_hz, rel=0.15)


def test_home_zeroes_the_readback_and_is_refused_while_enabled(rig: Rig) -> None:
    rig.axes.set_volts(1.0, 0.5)
    rig.master.power_on()
    rig.run_physics(0.5)
    with pytest.raises(CanopenFault, match="power off before homing"):
        rig.master.home()
    rig.master.power_off()
    wait_until(lambda: rig.master.measured_deg()[0] > 2.0, 1.0, "the readback reporting the x axis moved")
    rig.master.home()
    wait_until(lambda: rig.master.measured_deg() == (0.0, 0.0), 1.0, "the readback reporting the new zero")


def test_faulhaber_commands_answer_and_refuse_bad_arguments(rig: Rig) -> None:
    assert rig.master.command(0, FaulhaberCommand.OST) == 0
    rig.axes.set_volts(1.0, 0.0)
    rig.master.power_on()
    rig.run_physics(0.5)
    assert rig.master.command(0, FaulhaberCommand.POS) == 5_000
    with pytest.raises(CanopenFault, match="SOR 7 refused: INVALID_PARAMETER"):
        rig.master.command(0, FaulhaberCommand.SOR, 7)
    with pytest.raises(ValueError, match="axis must be 0"):
        rig.master.command(2, FaulhaberCommand.POS)


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_can_traffic_is_logged_and_read_back_by_python_can(tmp_path: Path, suffix: str) -> None:
    log_path = tmp_path / f"traffic{suffix}"
    bench = Rig(fast_config(log_file=str(log_path)))
    with bench.motors:
        bench.motors.start()
        bench.master.power_on()
        powered_on = [state.readback_count for state in bench.master.state()]
        # Two position readbacks of each drive after the enable: the status traffic of a running bus is in the log.
        wait_until(
            lambda: all(state.readback_count >= count + 2 for state, count in zip(bench.master.state(), powered_on)),
            1.0,
            "two readbacks from each drive after power on",
        )
    frames = list(can.LogReader(log_path))
    seen = {(frame.arbitration_id, frame.is_remote_frame, frame.is_rx) for frame in frames}
    for node_id in (1, 2):
        assert (0x600 + node_id, False, False) in seen  # SDO request, sent by the master
        assert (0x580 + node_id, False, True) in seen  # SDO response
        assert (0x700 + node_id, True, False) in seen  # node-guarding request
        assert (0x180 + node_id, False, True) in seen  # TxPDO1 statusword
        assert (0x280 + node_id, False, True) in seen  # TxPDO2 FAULHABER answers
        assert (0x300 + node_id, False, False) in seen  # RxPDO2 FAULHABER commands
        enable = [f for f in frames if f.arbitration_id == 0x200 + node_id and bytes(f.data) == b"\x0f\x00"]
        assert enable, "RxPDO1 enable-operation controlword missing"
        boot_ups = [f for f in frames if f.arbitration_id == 0x700 + node_id and bytes(f.data) == b"\x00"]
        assert boot_ups and all(f.is_rx for f in boot_ups)
        assert any(f.arbitration_id == 0 and bytes(f.data) == bytes([0x82, node_id]) for f in frames)


def test_log_file_suffix_must_be_asc_or_blf(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"traffic.txt: the file name must end in \.asc or \.blf, not '\.txt'"):
        config = fast_config()
        FaulhaberMotors(config, config.can, log_file=tmp_path / "traffic.txt")


def test_bring_up_without_controllers_fails_naming_the_node() -> None:
    config = fast_config(channel="endoscan-empty-bus", bootup_timeout_s=0.2)
    master = FaulhaberMotors(config, config.can)
    with pytest.raises(BringUpError, match="node 1 \\(x axis\\): no boot-up message within 0.2 s"):
        master.start()
    with pytest.raises(CanopenFault, match="not started"):
        master.power_on()


def test_an_unknown_can_interface_is_a_clear_fault() -> None:
    with pytest.raises(CanopenFault, match="cannot open CAN interface 'nosuchbus' channel 'endoscan'"):
        config = fast_config(interface="nosuchbus")
        FaulhaberMotors(config, config.can).start()


def test_can_configuration_is_strict_and_shipped_in_step() -> None:
    shipped = load_config()
    assert shipped.can == CanConfig()
    assert shipped.can.node_ids == (1, 2) and shipped.can.bitrate == 1_000_000
    with pytest.raises(ConfigError, match="can: Value error, node_ids must be two different"):
        parse_config({"can": {"node_ids": [3, 3]}})
    with pytest.raises(ConfigError, match="can.guard_time: unknown key"):
        parse_config({"can": {"guard_time": 50}})
    with pytest.raises(ConfigError, match="can.node_ids.1"):
        parse_config({"can": {"node_ids": [1, 128]}})


def test_a_supervision_cycle_that_comes_late_is_not_taken_for_a_lost_controller() -> None:
    """Stepped, so the lateness is exact: a second with no cycle at all (a paused process), then the cycles resume.
    The guard requests and queries were not sent meanwhile, so none went unanswered; a silent controller is still
    found after life_time_factor unanswered requests."""
    config = fast_config()
    clock = VirtualClock()
    faults: list[str] = []
    axes = ServoAxes(config.actuator, config.simulation.mechanics)
    motors = SimCanopenMotors(
        ServoAxesDrive(axes, config.actuator), config, config.can, on_fault=faults.append, clock=clock, stepped=True
    )
    with motors:
        motors.start()
        motors.power_on()

        def run(duration_s: float) -> None:
            for _ in range(round(duration_s / 0.005)):
                clock.advance(0.005)
                motors.on_time(clock.now_s())

        run(0.2)
        clock.advance(1.0)  # six life times of the master's guarding without a cycle
        run(0.2)
        assert faults == []
        assert [state.drive_state for state in motors.state()] == ["OPERATION ENABLED"] * 2
        assert motors.measured_deg() == (0.0, 0.0)

        motors.controllers[1].go_silent()
        run(config.can.guard_time_ms * (config.can.life_time_factor + 1) / 1000.0)
        lost = [cause for cause in faults if "node-guarding requests in a row" in cause]
        assert lost == [
            f"node 2 (y axis): no answer to {config.can.life_time_factor} node-guarding requests in a row (sent over "
            f"the last {config.can.guard_time_ms * config.can.life_time_factor} ms; life time "
            f"{config.can.guard_time_ms} ms x {config.can.life_time_factor}): controller lost"
        ]


def test_close_with_the_bus_off_and_the_drives_enabled_tries_every_step_and_raises_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    bench = Rig(fast_config())
    bench.motors.start()
    bench.master.power_on()
    master_threads = [t for t in threading.enumerate() if t.name == "canopen-supervisor"]
    bus = bench.master.bus
    assert bus is not None and master_threads

    def bus_off(msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("bus off")

    monkeypatch.setattr(bus, "send", bus_off)
    try:
        bench.master.close()  # power off (fails: logged), life guarding (skipped: the bus is down), disconnect
        assert bench.master.bus is None
        assert not any(thread.is_alive() for thread in master_threads)
        _, cause = bench.fault_matching("CAN bus")
        assert cause == "CAN bus: send failed (bus off)"
        assert bench.master.state()[0].power_requested is False
    finally:
        bench.motors.close()
