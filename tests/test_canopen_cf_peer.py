"""The master as shipped against two controllers built from the EDS with the canopen library's generic behaviour
(tests/cf_peer.py, written without the simulator's code): bring-up, both axes, power off, and the bus faults."""

from __future__ import annotations

import queue
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest
from cf_peer import APCMOD, LL, SOR, CfPeer

from drivers.canopen.faulhaber_master import BringUpError, CanopenFault, ControllerFault, FaulhaberMotors
from drivers.canopen.faulhaber_protocol import analog_limit_increments
from drivers.canopen.object_dictionary import SHIPPED_EDS
from endoscan.configuration import EndoscanConfig, parse_config
from waiting import wait_until

canopen.Network.NOTIFIER_SHUTDOWN_TIMEOUT = 0


class PeerRig:
    """Two peers (node ids 1, 2) and the master on a virtual channel of their own, with the faults it reports."""

    def __init__(self) -> None:
        self.channel = f"cf-peer-{uuid.uuid4().hex[:12]}"
        self.config: EndoscanConfig = parse_config(
            {"can": {"channel": self.channel, "response_timeout_s": 0.5, "bootup_timeout_s": 1.0}}
        )
        self.peers = tuple(CfPeer(node_id, self.channel, SHIPPED_EDS) for node_id in self.config.can.node_ids)
        self.faults: queue.Queue[str] = queue.Queue()
        self.master = FaulhaberMotors(self.config, self.config.can, on_fault=self.faults.put)

    def fault_matching(self, text: str, timeout_s: float = 2.0) -> str:
        seen = []
        while True:
            try:
                cause = self.faults.get(timeout=timeout_s)
            except queue.Empty:
                raise AssertionError(f"no fault mentioning {text!r}; saw {seen}") from None
            if text in cause:
                return cause
            seen.append(cause)

    def deg(self, increments: int) -> float:
        actuator = self.config.actuator
        return increments * 360.0 / (actuator.increments_per_rev * actuator.gear_ratio)


@pytest.fixture
def rig() -> Iterator[PeerRig]:
    bench = PeerRig()
    for peer in bench.peers:
        peer.start()
    bench.master.start()
    yield bench
    bench.master.close()
    for peer in bench.peers:
        peer.close()


def test_the_master_brings_peers_built_from_the_eds_up_drives_both_axes_and_powers_off(rig: PeerRig) -> None:
    limit = analog_limit_increments(rig.config.actuator)
    for state, peer in zip(rig.master.state(), rig.peers):
        assert (state.nmt_state, state.drive_state, state.faults) == ("OPERATIONAL", "SWITCH ON DISABLED", ())
        assert state.identity.device_name == "MCBL 3002 S CF" and state.identity.vendor_id == 0x147
        assert peer.node.nmt.state == "OPERATIONAL" and peer.state == "SWITCH ON DISABLED"
        assert peer.commands == [(SOR, 1), (LL, limit), (LL, -limit), (APCMOD, 0)]
        assert peer.fault_switches == 0xFFFF  # the fault configuration the master relies on
        assert peer.node.sdo[0x100C].raw == rig.config.can.guard_time_ms
        assert peer.node.sdo[0x100D].raw == rig.config.can.life_time_factor
        assert peer.node.sdo[0x6061].raw == -1
    rig.peers[0].analog_input_v, rig.peers[1].analog_input_v = 2.0, -1.0
    assert rig.master.measured_deg() == (0.0, 0.0)  # not driven yet

    rig.master.power_on()
    assert [peer.state for peer in rig.peers] == ["OPERATION ENABLED"] * 2
    assert all(peer.driven for peer in rig.peers)
    expected = (rig.deg(10_000), rig.deg(-5_000))
    wait_until(lambda: rig.master.measured_deg() == pytest.approx(expected), 2.0, "the readback of both axes")

    rig.master.power_off()
    assert [peer.state for peer in rig.peers] == ["SWITCH ON DISABLED"] * 2
    assert rig.master.measured_deg() == pytest.approx(expected)  # the axes stay where they were
    assert rig.faults.empty()
    rig.master.close()
    assert [peer.node.sdo[0x100C].raw for peer in rig.peers] == [0, 0]  # life guarding off before the master left


def test_an_emcy_from_a_drive_its_fault_switches_leave_enabled_makes_the_master_disable_it(rig: PeerRig) -> None:
    rig.master.power_on()
    rig.peers[1].node.sdo[0x2320][3].raw = 0  # the default: an error only sends the EMCY
    rig.peers[1].raise_error(0x2310)
    cause = rig.fault_matching("EMCY 0x2310")
    assert cause.startswith("node 2 (y axis)") and "over-current" in cause
    wait_until(
        lambda: rig.master.state()[1].drive_state == "SWITCH ON DISABLED", 1.0, "the master switching node 2 off"
    )
    assert rig.peers[1].state == "SWITCH ON DISABLED"
    assert rig.peers[0].state == "OPERATION ENABLED"  # the healthy drive holds
    with pytest.raises(ControllerFault, match="node 2 \\(y axis\\): EMCY 0x2310"):
        rig.master.measured_deg()
    with pytest.raises(CanopenFault, match="node 2 \\(y axis\\): .*EMCY 0x2310.*reset the fault"):
        rig.master.power_on()
    rig.master.reset_fault()
    rig.master.power_on()
    assert [peer.state for peer in rig.peers] == ["OPERATION ENABLED"] * 2


def test_a_controller_that_reboots_mid_run_is_a_named_fault_and_is_brought_up_again_by_reset(rig: PeerRig) -> None:
    rig.master.power_on()
    rig.peers[1].reboot(application=True)
    cause = rig.fault_matching("rebooted")
    assert cause == "node 2 (y axis): the motor controller rebooted (boot-up message) and lost its configuration"
    with pytest.raises(ControllerFault, match="rebooted"):
        rig.master.measured_deg()
    assert rig.peers[1].fault_switches == 0 and rig.peers[1].state == "SWITCH ON DISABLED"

    rig.master.reset_fault()
    x, y = rig.master.state()
    assert (y.nmt_state, y.drive_state, y.faults) == ("OPERATIONAL", "SWITCH ON DISABLED", ())
    assert rig.peers[1].fault_switches == 0xFFFF and rig.peers[1].commands[-1] == (APCMOD, 0)
    rig.master.power_on()
    assert [peer.state for peer in rig.peers] == ["OPERATION ENABLED"] * 2
    assert all(state.faults == () for state in rig.master.state())

    # After the recovery the toggle bit is followed anew; one that then fails to alternate is a fault.
    rig.peers[1].repeat_next_toggle = True
    cause = rig.fault_matching("toggle bit")
    assert cause.startswith("node 2 (y axis): node-guarding toggle bit did not alternate")


def test_a_send_failure_is_a_can_bus_fault_and_close_releases_the_bus_and_every_thread(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rig = PeerRig()
    for peer in rig.peers:
        peer.start()
    before = set(threading.enumerate())
    try:
        rig.master.start()
        rig.master.power_on()

        def bus_off(msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("bus off")

        bus = rig.master.bus
        assert bus is not None
        monkeypatch.setattr(bus, "send", bus_off)
        assert rig.fault_matching("CAN bus") == "CAN bus: send failed (bus off)"
        with pytest.raises(ControllerFault, match="^CAN bus: send failed \\(bus off\\)$"):
            rig.master.measured_deg()
        assert all(state.faults == ("CAN bus: send failed (bus off)",) for state in rig.master.state())
        with pytest.raises(CanopenFault, match="CAN bus: send failed \\(bus off\\): node 1 .*node 2"):
            rig.master.power_off()
        started = [t for t in set(threading.enumerate()) - before if not isinstance(t, threading.Timer)]
        assert {t.name for t in started} >= {"canopen-supervisor"} and len(started) >= 2  # and the notifier

        rig.master.close()  # does not raise
        assert rig.master.bus is None
        assert not [t.name for t in started if t.is_alive()]
    finally:
        rig.master.close()
        for peer in rig.peers:
            peer.close()


def test_an_error_frame_on_the_bus_is_a_can_bus_fault(rig: PeerRig) -> None:
    with can.Bus(interface="virtual", channel=rig.channel) as other:
        other.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))
    assert rig.fault_matching("CAN bus") == "CAN bus: error frame (bus off)"
    with pytest.raises(ControllerFault, match="CAN bus: error frame \\(bus off\\)"):
        rig.master.measured_deg()


def test_a_controller_whose_fixed_maps_differ_from_the_eds_is_refused_naming_the_pdo_and_the_eds(
    tmp_path: Path,
) -> None:
    """The peer maps the old layout (result code, value, status all in 0x2302): the master compares with the EDS."""
    other = tmp_path / "other_firmware.eds"
    eds = SHIPPED_EDS.read_text()
    other.write_text(
        eds.replace(
            "DefaultValue=0x23010108\nPDOMapping=0\n\n[1A01sub2]", "DefaultValue=0x23020108\nPDOMapping=0\n\n[1A01sub2]"
        )
    )
    rig = PeerRig()
    rig.peers = tuple(CfPeer(node_id, rig.channel, other) for node_id in rig.config.can.node_ids)
    for peer in rig.peers:
        peer.start()
    try:
        with pytest.raises(BringUpError) as refused:
            rig.master.start()
        assert str(refused.value) == (
            "node 1 (x axis): TxPDO2_node1 is enabled at COB-ID 0x281 mapping (0x2302:01 8 bit, 0x2302:01 32 bit, "
            "0x2302:02 8 bit); the EDS MCBL3002S_CF.eds has 0x281 mapping (0x2301:01 8 bit, 0x2302:01 32 bit, "
            "0x2302:02 8 bit)"
        )
        assert rig.master.bus is None
    finally:
        for peer in rig.peers:
            peer.close()


def test_can_eds_file_points_the_master_to_another_eds(tmp_path: Path) -> None:
    vendor = tmp_path / "vendor_MCBL3002S_CF.eds"
    vendor.write_text(SHIPPED_EDS.read_text())
    rig = PeerRig()
    config = parse_config({"can": {"channel": rig.channel, "eds_file": str(vendor), "bootup_timeout_s": 1.0}})
    assert config.can.eds_file == vendor
    master = FaulhaberMotors(config, config.can)
    for peer in rig.peers:
        peer.start()
    try:
        master.start()
        assert [state.drive_state for state in master.state()] == ["SWITCH ON DISABLED"] * 2
    finally:
        master.close()
        for peer in rig.peers:
            peer.close()
