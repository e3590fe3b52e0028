"""`endoscan doctor` and the device wiring behind it: the simulated instrument checked through its real CANopen path,
and every kind of missing device reported in one line instead of a traceback."""

from __future__ import annotations

import json
from pathlib import Path

import can
import canopen
import pytest

from drivers.canopen.object_dictionary import FAULHABER_VENDOR_ID
from drivers.daq.nidaq import PACKAGE_MISSING_MESSAGE
from drivers.daq.setpoint_limits import output_limit_v
from endoscan.cli import main
from endoscan.commands.doctor import CAMERA_MEASURE_S, DEGRADED_DROP_FRACTION, DEGRADED_FPS_FRACTION, DEVICES
from endoscan.configuration import DEFAULT_CONFIG_PATH, EndoscanConfig, load_config, parse_config
from endoscan.devices import DeviceUnavailable, open_devices
from engine.clock import VirtualClock
from engine.config import ConfigError
from engine.engine_devices import EngineDevices


@pytest.fixture(autouse=True)
def prompt_can_shutdown(monkeypatch: pytest.MonkeyPatch) -> None:
    """canopen joins each bus's receive thread for up to this long on disconnect; the doctor's buses are idle."""
    monkeypatch.setattr(canopen.Network, "NOTIFIER_SHUTDOWN_TIMEOUT", 0)


def write_config(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "endoscan.toml"
    path.write_text(text)
    return path


def run_doctor(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, list[str]]:
    """Exit status, stdout, and the doctor's own stderr lines (OpenCV may add lines of its own)."""
    status = main(["doctor", *args])
    captured = capsys.readouterr()
    return status, captured.out, [line for line in captured.err.splitlines() if line.startswith("endoscan doctor:")]


def by_device(out: str) -> dict[str, dict]:
    return {report["device"]: report for report in json.loads(out)}


def test_doctor_finds_every_device_of_the_simulated_instrument_working(capsys):
    config = load_config()
    status, out, errors = run_doctor(capsys, "--json")
    reports = by_device(out)
    assert list(reports) == list(DEVICES)
    assert all(report["ok"] and report["backend"] == "sim" for report in reports.values())
    assert [reports[device]["status"] for device in ("motors", "daq", "laser")] == ["ok", "ok", "ok"]
    # The simulated camera renders in a process of its own: on a loaded machine it drops frames, and the doctor
    # says so. Whichever it measured, its verdict and the exit status follow from its own figures.
    camera = reports["camera"]["details"]
    keeps_rate = camera["measured_fps"] >= DEGRADED_FPS_FRACTION * camera["configured_fps"]
    keeps_frames = camera["frames_dropped"] <= DEGRADED_DROP_FRACTION * (camera["frames"] + camera["frames_dropped"])
    if keeps_rate and keeps_frames:
        assert (status, errors, reports["camera"]["status"]) == (0, [], "ok")
    else:
        assert (status, reports["camera"]["status"]) == (1, "degraded")
        assert errors == [f"endoscan doctor: camera (sim) degraded: {'; '.join(reports['camera']['degraded'])}"]

    controllers = reports["motors"]["details"]["controllers"]
    assert [(c["node_id"], c["axis"]) for c in controllers] == [
        (config.can.node_ids[0], "x"),
        (config.can.node_ids[1], "y"),
    ]
    for controller in controllers:
        assert controller["nmt_state"] == "OPERATIONAL"
        assert controller["cia402_states"] == {
            "brought_up": "SWITCH ON DISABLED",
            "power_on": "OPERATION ENABLED",
            "power_off": "SWITCH ON DISABLED",
        }
        assert controller["identity"]["vendor_id"] == f"0x{FAULHABER_VENDOR_ID:08X}"
        assert int(controller["identity"]["device_type"], 16) & 0xFFFF == 402
        assert controller["identity"]["firmware"]
        assert controller["position_readbacks"] >= 1 and controller["position_increments"] == 0
    serials = {controller["identity"]["serial_number"] for controller in controllers}
    assert len(serials) == 2

    limit_v = output_limit_v(config.actuator)
    assert reports["daq"]["details"]["output_range_v"] == [-limit_v, limit_v]

    camera = reports["camera"]["details"]
    probe = config.active_probe
    assert (camera["width_px"], camera["height_px"], camera["dtype"]) == (probe.camera_px, probe.camera_px, "uint8")
    assert camera["stated_fps"] == probe.fps
    # Frames the camera delivers in the measuring window: never more than its rate allows.
    assert 2 <= camera["frames"] <= CAMERA_MEASURE_S * probe.fps + 1
    assert 0 < camera["measured_fps"] <= probe.fps * 1.01

    assert reports["laser"]["details"] == {"interlock_closed": True, "pulse_ms": config.laser.pulse_ms}


def test_a_camera_slower_than_configured_is_degraded_in_plain_words_and_exits_1(tmp_path, capsys):
    # 2000 fps of 640 x 640 frames: more than the simulated camera's process can render, so it drops frames and
    # delivers far fewer than the configuration states. Measured, not assumed.
    shipped = DEFAULT_CONFIG_PATH.read_text(encoding="utf-8")
    assert shipped.count("\nfps = 120.0\n") == 1  # the active probe's (gastroflex_uhd)
    path = write_config(tmp_path, shipped.replace("\nfps = 120.0\n", "\nfps = 2000.0\n"))
    status, out, errors = run_doctor(capsys, "--config", str(path), "--device", "camera", "--json")
    [report] = json.loads(out)
    details = report["details"]
    assert (status, report["ok"], report["status"]) == (1, True, "degraded")
    assert details["configured_fps"] == 2000.0
    assert details["measured_fps"] < DEGRADED_FPS_FRACTION * 2000.0 and details["frames_dropped"] > 0
    reasons = report["degraded"]
    assert reasons[0] == (
        f"it delivered {details['measured_fps']:.1f} frames per second where the configuration states 2000"
    )
    assert errors == [f"endoscan doctor: camera (sim) degraded: {'; '.join(reasons)}"]
    status, out, _ = run_doctor(capsys, "--config", str(path), "--device", "camera")
    assert status == 1 and out.split()[:3] == ["camera", "sim", "DEGRADED"]


def test_doctor_logs_the_motors_can_traffic_for_python_can_to_read(tmp_path, capsys):
    log_path = tmp_path / "doctor.asc"
    status, _, errors = run_doctor(capsys, "--device", "motors", "--can-log", str(log_path))
    assert (status, errors) == (0, [])
    frames = list(can.LogReader(log_path))
    ids = {(frame.arbitration_id, frame.is_remote_frame) for frame in frames}
    for node_id in (1, 2):
        assert {
            (0x600 + node_id, False),
            (0x580 + node_id, False),
            (0x700 + node_id, True),
            (0x180 + node_id, False),
        } <= ids
        # The CiA 402 walk the doctor does: enable operation, then disable voltage, by RxPDO1.
        controlwords = [bytes(f.data) for f in frames if f.arbitration_id == 0x200 + node_id]
        assert b"\x0f\x00" in controlwords and controlwords[-1] == b"\x00\x00"


def test_a_can_log_that_is_neither_asc_nor_blf_is_refused_in_one_line(tmp_path, capsys):
    status, _, errors = run_doctor(capsys, "--can-log", str(tmp_path / "doctor.log"))
    assert status == 2
    assert errors == [
        f"endoscan doctor: --can-log CAN log {tmp_path / 'doctor.log'}: the file name must end in "
        f".asc or .blf, not '.log'"
    ]
    assert not (tmp_path / "doctor.log").exists()


def test_a_missing_ni_daq_fails_only_the_daq_and_exits_2(tmp_path, capsys):
    path = write_config(tmp_path, '[devices]\ndaq = "nidaq"\n')
    status, out, errors = run_doctor(capsys, "--config", str(path), "--json")
    reports = by_device(out)
    assert status == 2
    assert reports["daq"] == {
        "device": "daq",
        "backend": "nidaq",
        "ok": False,
        "status": "failed",
        "error": PACKAGE_MISSING_MESSAGE,
    }
    # The only failure; the simulated camera may add a "degraded" line of its own on a loaded machine.
    failures = [line for line in errors if ") degraded: " not in line]
    assert failures == [f"endoscan doctor: daq (nidaq): {PACKAGE_MISSING_MESSAGE}"]
    assert [device for device, report in reports.items() if report["ok"]] == ["motors", "camera", "laser"]


def test_an_opencv_camera_that_is_not_there_is_named_in_one_line(tmp_path, capsys):
    device = tmp_path / "video9"
    path = write_config(tmp_path, f'[devices]\ncamera = "opencv"\n[camera]\nkind = "opencv"\ndevice = "{device}"\n')
    status, out, errors = run_doctor(capsys, "--config", str(path), "--device", "camera")
    assert status == 2
    assert out.split() == ["camera", "opencv", "FAILED"]
    assert errors == [f"endoscan doctor: camera (opencv): camera {str(device)!r}: cannot be opened by OpenCV"]


def test_a_can_interface_that_does_not_exist_is_named_in_one_line(tmp_path, capsys):
    path = write_config(tmp_path, '[devices]\nmotors = "canopen"\n[can]\ninterface = "socketcan"\nchannel = "vcan9"\n')
    status, out, errors = run_doctor(capsys, "--config", str(path), "--device", "motors", "--json")
    [report] = json.loads(out)
    assert (status, report["device"], report["backend"], report["ok"]) == (2, "motors", "canopen", False)
    assert report["error"].startswith("cannot open CAN interface 'socketcan' channel 'vcan9': ")
    assert errors == [f"endoscan doctor: motors (canopen): {report['error']}"]


def test_open_devices_on_a_virtual_clock_drives_the_in_process_simulated_instrument():
    config = EndoscanConfig()
    devices = open_devices(config, VirtualClock())
    try:
        assert isinstance(devices, EngineDevices) and devices.sim is not None
        devices.motors.power_on()  # brought up through CANopen with the power stages off
        devices.analog_out.write_v(1.0, -0.5, 0.0)
        devices.analog_out.write_v(1.0, -0.5, 1.0)
        x_deg, y_deg = devices.motors.measured_deg()
        # One second after the step the servo has settled on its command: deg_per_v per volt.
        assert (x_deg, y_deg) == pytest.approx((config.actuator.deg_per_v, -0.5 * config.actuator.deg_per_v), abs=0.01)
        frame = devices.camera.grab(1.0)
        assert frame is not None and frame.pixels.shape == (640, 640)
        assert devices.laser.interlock_ok()
    finally:
        devices.close()


def test_open_devices_reports_a_missing_device_as_device_unavailable():
    config = parse_config({"devices": {"daq": "nidaq"}})
    with pytest.raises(DeviceUnavailable) as raised:
        open_devices(config, VirtualClock())
    assert (raised.value.device, raised.value.cause) == ("daq", PACKAGE_MISSING_MESSAGE)
    assert str(raised.value) == f"daq (nidaq): {PACKAGE_MISSING_MESSAGE}"


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (
            {"devices": {"motors": "nidaq"}},
            "devices: Value error, motors: backend 'nidaq' cannot drive it; one of: sim, canopen",
        ),
        (
            {"devices": {"camera": "opencv"}},
            "(top level): Value error, devices.camera is 'opencv' but camera.kind is "
            "'sim': they name the same camera and must agree",
        ),
        (
            {"daq": {"motor1_ao": "Dev1/ao0", "motor2_ao": "Dev1/ao0"}},
            "daq: Value error, motor1_ao and motor2_ao are both 'Dev1/ao0': each motor needs its own channel",
        ),
    ],
)
def test_device_configuration_that_cannot_work_stops_at_load(data, message):
    with pytest.raises(ConfigError) as raised:
        parse_config(data, "endoscan.toml")
    assert str(raised.value) == f"endoscan.toml: {message}"
