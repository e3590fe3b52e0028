"""`endoscan doctor`: open every configured device and report what was found, before anyone relies on it.

Each device is checked on its own, so one missing device does not hide the state of the others:
  - motors: the two controllers brought up over CANopen, walked to Operation Enabled and back, with their NMT and
    CiA 402 states, identity and firmware. The simulated instrument's motors are its simulated Faulhaber
    controllers on a CANopen virtual bus, so the whole CANopen path of the real instrument runs; --can-log FILE
    keeps the traffic (.asc or .blf);
  - daq: the analog outputs' range and channels;
  - camera: resolution and frame rate, measured over CAMERA_MEASURE_S of frames and compared with the configured
    rate (the active probe's fps): a rate below DEGRADED_FPS_FRACTION of it, or more than DEGRADED_DROP_FRACTION of
    the frames dropped, is degraded;
  - laser: the state of the hardware-enable (interlock) input.
Each device's status is "ok", "degraded" (it works, but not as the configuration states: it can be used, with the
reason in plain words) or "failed" (missing or not working). Exit status 0 when every device is ok, 1 when some are
degraded and none failed, 2 when any failed; one line per degraded or failed device on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

from drivers.cameras.errors import CameraUnavailableError
from drivers.canopen.can_log import log_writer_for
from drivers.canopen.faulhaber_master import CanopenFault, ControllerState, FaulhaberMotors
from drivers.daq.setpoint_limits import output_limit_v
from endoscan.cli import CommandError
from endoscan.configuration import Backend, EndoscanConfig, load_config, parse_config
from endoscan.devices import DeviceBuilder, DeviceUnavailable
from engine.clock import RealClock

DEVICES = ("motors", "daq", "camera", "laser")
CAMERA_MEASURE_S = 0.5
DEGRADED_FPS_FRACTION = 0.9
"""A camera delivering less than this fraction of its configured frame rate is degraded."""
DEGRADED_DROP_FRACTION = 0.1
"""A camera dropping more than this fraction of its frames (gaps in its own frame counter) is degraded."""
EXIT_OK, EXIT_DEGRADED, EXIT_FAILED = 0, 1, 2
_CAMERA_BUFFER_DRAIN_FRAMES = 64
_CAMERA_POLL_S = 0.002


class CheckFailed(Exception):
    """A device that opened but does not work as it must; the message is one line."""


class Status(str, Enum):
    ok = "ok"
    degraded = "degraded"
    failed = "failed"


@dataclass(frozen=True)
class DeviceReport:
    """One device's outcome. ok means usable (status ok or degraded); degraded carries the reasons in plain words."""

    device: str
    backend: str
    ok: bool
    details: dict[str, Any] | None = None
    error: str | None = None
    degraded: tuple[str, ...] = ()

    @property
    def status(self) -> Status:
        if not self.ok:
            return Status.failed
        return Status.degraded if self.degraded else Status.ok

    def to_dict(self) -> dict[str, Any]:
        outcome: dict[str, Any] = {"details": self.details} if self.ok else {"error": self.error}
        if self.degraded:
            outcome["degraded"] = list(self.degraded)
        return {"device": self.device, "backend": self.backend, "ok": self.ok, "status": self.status.value, **outcome}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("doctor", help="open each configured device and report what it finds")
    parser.add_argument("--config", help="instrument configuration (TOML); default: the shipped one")
    parser.add_argument(
        "--device", action="append", choices=DEVICES, help="check only this device (repeatable); default: all four"
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("--can-log", type=Path, help="write the motors' CAN traffic to this .asc or .blf file")
    parser.set_defaults(handler=_doctor)


def _config(args: argparse.Namespace) -> EndoscanConfig:
    config = load_config(args.config)
    if args.can_log is None:
        return config
    try:
        log_writer_for(args.can_log)
    except ValueError as error:
        raise CommandError(f"--can-log {error}") from None
    data = config.model_dump(mode="json")
    data["can"]["log_file"] = str(args.can_log)
    return parse_config(data, source="command line")


def _doctor(args: argparse.Namespace) -> int:
    config = _config(args)
    devices = [device for device in DEVICES if args.device is None or device in args.device]
    with ExitStack() as stack:
        builder = DeviceBuilder(config, RealClock())
        stack.callback(builder.close)
        reports = [check_device(device, builder, stack) for device in devices]
    if args.json:
        print(json.dumps([report.to_dict() for report in reports], indent=2))
    else:
        for report in reports:
            outcome = {
                Status.ok: "ok  ",
                Status.degraded: "DEGRADED  ",
                Status.failed: "FAILED",
            }[report.status]
            print(f"{report.device:<7} {report.backend:<12} {outcome}{json.dumps(report.details) if report.ok else ''}")
    for report in reports:
        if report.status is Status.failed:
            print(f"endoscan doctor: {report.device} ({report.backend}): {report.error}", file=sys.stderr)
        elif report.status is Status.degraded:
            reasons = "; ".join(report.degraded)
            print(f"endoscan doctor: {report.device} ({report.backend}) degraded: {reasons}", file=sys.stderr)
    statuses = {report.status for report in reports}
    if Status.failed in statuses:
        return EXIT_FAILED
    return EXIT_DEGRADED if Status.degraded in statuses else EXIT_OK


def check_device(device: str, builder: DeviceBuilder, stack: ExitStack) -> DeviceReport:
    """Open and exercise one device; whatever makes it unusable becomes the report's one-line error."""
    backend = getattr(builder.config.devices, device).value
    try:
        details = _CHECKS[device](builder, stack)
    except DeviceUnavailable as error:
        return DeviceReport(device, backend, ok=False, error=error.cause)
    except (CanopenFault, CameraUnavailableError, CheckFailed) as error:
        return DeviceReport(device, backend, ok=False, error=" ".join(str(error).split()))
    return DeviceReport(device, backend, ok=True, details=details, degraded=tuple(_DEGRADATIONS[device](details)))


def _check_motors(builder: DeviceBuilder, stack: ExitStack) -> dict[str, Any]:
    return {"controllers": _exercise_drives(builder.motor_master())}


def _exercise_drives(master: FaulhaberMotors) -> list[dict[str, Any]]:
    """Operation Enabled and back on both controllers, with the states seen at each step."""
    brought_up = master.state()
    master.power_on()
    enabled = master.state()
    master.power_off()
    powered_off = master.state()
    faults = [fault for state in powered_off for fault in state.faults]
    if faults:
        raise CheckFailed("; ".join(faults))
    return [_controller_report(*states) for states in zip(brought_up, enabled, powered_off)]


def _controller_report(
    brought_up: ControllerState, enabled: ControllerState, powered_off: ControllerState
) -> dict[str, Any]:
    identity = powered_off.identity
    return {
        "node_id": powered_off.node_id,
        "axis": powered_off.axis,
        "nmt_state": powered_off.nmt_state,
        "cia402_states": {
            "brought_up": brought_up.drive_state,
            "power_on": enabled.drive_state,
            "power_off": powered_off.drive_state,
        },
        "statusword": f"0x{powered_off.statusword:04X}" if powered_off.statusword is not None else None,
        "identity": None
        if identity is None
        else {
            "device_type": f"0x{identity.device_type:08X}",
            "vendor_id": f"0x{identity.vendor_id:08X}",
            "product_code": f"0x{identity.product_code:08X}",
            "revision": f"0x{identity.revision:08X}",
            "serial_number": identity.serial_number,
            "device_name": identity.device_name,
            "firmware": identity.software_version,
        },
        "position_increments": powered_off.position_increments,
        "position_readbacks": powered_off.readback_count,
    }


def _check_daq(builder: DeviceBuilder, stack: ExitStack) -> dict[str, Any]:
    config = builder.config
    builder.analog_out()
    limit_v = output_limit_v(config.actuator)
    simulated = config.devices.daq is Backend.SIM
    return {
        "output_range_v": [-limit_v, limit_v],
        "channels": {
            "motor1": "simulated" if simulated else config.daq.motor1_ao,
            "motor2": "simulated" if simulated else config.daq.motor2_ao,
        },
    }


def _check_camera(builder: DeviceBuilder, stack: ExitStack) -> dict[str, Any]:
    camera = builder.camera()
    clock = builder.clock
    # Frames the driver buffered before the measurement are taken first, so that only the window's own count.
    for _ in range(_CAMERA_BUFFER_DRAIN_FRAMES):
        if camera.grab(clock.now_s()) is None:
            break
    frames = []
    end_s = clock.now_s() + CAMERA_MEASURE_S
    while (now_s := clock.now_s()) < end_s:
        frame = camera.grab(now_s)
        if frame is not None:
            frames.append(frame)
        time.sleep(_CAMERA_POLL_S)
    if not frames:
        raise CheckFailed(f"no frame within {CAMERA_MEASURE_S} s (the camera states {camera.fps:g} fps)")
    first, last = frames[0], frames[-1]
    span_s = last.t_acq_s - first.t_acq_s
    return {
        "width_px": int(last.pixels.shape[1]),
        "height_px": int(last.pixels.shape[0]),
        "dtype": str(last.pixels.dtype),
        "stated_fps": camera.fps,
        "measured_fps": (len(frames) - 1) / span_s if span_s > 0 else None,
        "frames": len(frames),
        "frames_dropped": last.seq - first.seq + 1 - len(frames),
        "measured_over_s": CAMERA_MEASURE_S,
        "configured_fps": builder.config.active_probe.fps,
    }


def _camera_degradations(details: dict[str, Any]) -> list[str]:
    """What the camera's measurement says against the configuration, in plain words (empty when it keeps to it)."""
    reasons = []
    configured_fps, measured_fps = details["configured_fps"], details["measured_fps"]
    if measured_fps is None or measured_fps < DEGRADED_FPS_FRACTION * configured_fps:
        measured = "no rate (one frame)" if measured_fps is None else f"{measured_fps:.1f} frames per second"
        reasons.append(f"it delivered {measured} where the configuration states {configured_fps:g}")
    dropped, frames = details["frames_dropped"], details["frames"]
    if dropped > DEGRADED_DROP_FRACTION * (frames + dropped):
        reasons.append(f"it dropped {dropped} of {frames + dropped} frames in {CAMERA_MEASURE_S:g} s")
    return reasons


def _no_degradations(details: dict[str, Any]) -> list[str]:
    return []


def _check_laser(builder: DeviceBuilder, stack: ExitStack) -> dict[str, Any]:
    config = builder.config
    laser = builder.laser()
    details: dict[str, Any] = {"interlock_closed": laser.interlock_ok(), "pulse_ms": config.laser.pulse_ms}
    if config.devices.laser is Backend.DAQ_TRIGGER:
        details.update(
            counter=config.daq.laser_counter,
            trigger_terminal=config.daq.laser_trigger_terminal,
            enable_line=config.daq.laser_enable_line,
            enable_active_high=config.daq.laser_enable_active_high,
        )
    return details


_DEGRADATIONS: dict[str, Callable[[dict[str, Any]], list[str]]] = {
    "motors": _no_degradations,
    "daq": _no_degradations,
    "camera": _camera_degradations,
    "laser": _no_degradations,
}

_CHECKS: dict[str, Callable[[DeviceBuilder, ExitStack], dict[str, Any]]] = {
    "motors": _check_motors,
    "daq": _check_daq,
    "camera": _check_camera,
    "laser": _check_laser,
}
