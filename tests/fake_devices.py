"""Fake devices for engine unit tests where the simulated instrument is not the point.

Each fake implements one device protocol of engine.ports as plainly as the protocol allows, keeps a record of
what the engine did to it, and fails when a test tells it to, raising as the protocol says the real device raises.
Nothing here models physics: the motors' encoders report the analog set-values at once (or what a test programs),
the camera serves the image it is shown at a fixed frame rate, the laser notes when it fired. A test that needs the
tip to lag, the tissue to drag or the bundle to blur uses the simulated instrument (endoscan.procedures) instead.

fake_engine() builds a real Engine on a VirtualClock over a set of these, stepped by the test with advance();
FakeRig.calibrate() gives it a synthetic bundle's darkfield and a still tissue image, so that it tracks (the probe
never appears to move) and can aim the laser.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime

import cv2
import numpy as np

from endoscan.configuration import load_config
from engine.clock import VirtualClock
from engine.config import InstrumentConfig
from engine.engine import Engine
from engine.engine_devices import EngineDevices
from engine.engine_settings import EngineSettings
from engine.instrument_state import Decision, InstrumentState
from engine.ports import Frame, LaserHealth
from engine.probe_calibration import ProbeCalibration
from engine.process_setup import use_one_opencv_thread


class DeviceFailure(RuntimeError):
    """What a fake (or a wrapped) device raises once told to fail."""


@dataclass
class FakeAnalogOut:
    """An AnalogOut that keeps every write as (t_s, v1_v, v2_v); raises DeviceFailure(fail_with) once told to."""

    writes: list[tuple[float, float, float]] = field(default_factory=list)
    fail_with: str | None = None

    def write_v(self, v1_v: float, v2_v: float, t_s: float) -> None:
        if self.fail_with is not None:
            raise DeviceFailure(self.fail_with)
        self.writes.append((t_s, v1_v, v2_v))

    @property
    def last_v(self) -> tuple[float, float]:
        """The voltages the outputs hold now: the last write's, 0 V before any."""
        if not self.writes:
            return 0.0, 0.0
        _, v1_v, v2_v = self.writes[-1]
        return v1_v, v2_v

    def writes_after(self, t_s: float) -> np.ndarray:
        """The writes later than t_s, one row (t_s, v1_v, v2_v) each."""
        data = np.array(self.writes, dtype=float).reshape(-1, 3)
        return data[data[:, 0] > t_s]


class FakeCamera:
    """A Camera that serves the image it is shown, frame k acquired at k / fps.

    grab(t_s) returns the newest frame acquired by t_s that was not handed out yet, or None: like a camera driver
    that keeps only its newest buffer, the frames a slow reader missed are dropped and their numbers skipped.
    """

    def __init__(self, pixels: np.ndarray, fps: float, um_per_px: float) -> None:
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a positive number, got {fps}")
        self._fps = float(fps)
        self._um_per_px = float(um_per_px)
        self._pixels = self._frozen(pixels)
        self._last_seq = -1
        self.frames_served = 0
        self.fail_with: str | None = None
        self.paused = False
        """While True, no frame is acquired (a camera that stalls without an error)."""

    @staticmethod
    def _frozen(pixels: np.ndarray) -> np.ndarray:
        """A read-only copy: every frame of one image shares it, and no consumer may change what others see."""
        image = np.array(pixels, copy=True)
        image.setflags(write=False)
        return image

    def show(self, pixels: np.ndarray) -> None:
        """From now on the frames carry this image."""
        self._pixels = self._frozen(pixels)

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def shape_px(self) -> tuple[int, int]:
        """(rows, columns) of the image shown."""
        rows, cols = self._pixels.shape[:2]
        return rows, cols

    def grab(self, t_s: float) -> Frame | None:
        if self.fail_with is not None:
            raise DeviceFailure(self.fail_with)
        seq = math.floor(t_s * self._fps + 1e-9)  # slack for times summed from control periods
        if self.paused:
            self._last_seq = max(self._last_seq, seq)
            return None
        if seq <= self._last_seq:
            return None
        self._last_seq = seq
        self.frames_served += 1
        return Frame(seq=seq, t_acq_s=seq / self._fps, pixels=self._pixels, um_per_px=self._um_per_px)


class FakeMotorAxes:
    """MotorAxes whose encoders report the analog set-values at once while the drives are powered (and not stalled).

    As on the real controllers: unpowered axes hold still, home() zeroes the encoders and is refused while powered,
    a reported fault switches the drives off and keeps them from powering on until reset_fault(). measured_deg()
    raises once for each fault reported since the last call, and on every call while the readback is stale.
    Every command is recorded in `calls`; refuse[command] makes that command raise with the text given.
    """

    def __init__(self, analog_out: FakeAnalogOut, deg_per_v: float) -> None:
        self._analog_out = analog_out
        self._deg_per_v = float(deg_per_v)
        self.powered = False
        self.in_fault = False
        self.calls: list[str] = []
        self.refuse: dict[str, str] = {}
        self.readback_deg: tuple[float, float] | None = None
        """Programmed encoder angles; None: the angles the set-values drive the axes to."""
        self.stale_with: str | None = None
        """While set, the readback is stale: measured_deg() raises DeviceFailure with this text."""
        self.stalled = False
        """While True, the axes stay where they are whatever the set-values (a motor that stalls without reporting a
        fault): the readback stays fresh and reports them there."""
        self._reported: list[str] = []
        self._zero_deg = np.zeros(2)
        self._held_deg = np.zeros(2)

    def _command(self, name: str) -> None:
        self.calls.append(name)
        if name in self.refuse:
            raise DeviceFailure(self.refuse[name])

    def _axes_deg(self) -> np.ndarray:
        """Where the axes are: following the set-values while powered, held where they were otherwise."""
        if self.powered and not self.stalled:
            self._held_deg = np.array(self._analog_out.last_v) * self._deg_per_v
        return self._held_deg

    @property
    def axes_deg(self) -> np.ndarray:
        """Where the axes are now, whatever the readback says (a test's ground truth)."""
        return self._axes_deg().copy()

    def power_on(self) -> None:
        self._command("power_on")
        if self.in_fault:
            raise DeviceFailure("drive is in FAULT: reset the fault first")
        self.powered = True

    def power_off(self) -> None:
        self._command("power_off")
        self._axes_deg()
        self.powered = False

    def home(self) -> None:
        self._command("home")
        if self.powered:
            raise DeviceFailure("power off before homing")
        self._zero_deg = self._axes_deg().copy()

    def reset_fault(self) -> None:
        self._command("reset_fault")
        self.in_fault = False
        self._axes_deg()
        self.powered = False

    def report_fault(self, cause: str) -> None:
        """A controller reports a fault: its drive leaves operation, and the next readback raises with the cause."""
        self._axes_deg()
        self.powered = False
        self.in_fault = True
        self._reported.append(cause)

    def measured_deg(self) -> tuple[float, float]:
        if self._reported:
            raise DeviceFailure(self._reported.pop(0))
        if self.stale_with is not None:
            raise DeviceFailure(self.stale_with)
        if self.readback_deg is not None:
            return self.readback_deg
        a1, a2 = self._axes_deg() - self._zero_deg
        return float(a1), float(a2)


@dataclass
class FakeLaser:
    """A Laser whose hardware enable input is `enable_ok`; keeps the time of every pulse it fired, every watchdog
    feed, shut-off and re-arm.

    Like the real laser it refuses to fire with its enable input open or while latched off. fail_with makes fire()
    raise, and enable_fails_with makes reading the enable input raise (a broken digital input); watchdog_latch and
    pulses_cut_short are what the hardware reports at the next keep_alive() (a watchdog that expired, pulses the
    enable input ended).
    """

    enable_ok: bool = True
    fired_at_s: list[float] = field(default_factory=list)
    fail_with: str | None = None
    enable_fails_with: str | None = None
    fed_at_s: list[float] = field(default_factory=list)
    shut_offs: list[str] = field(default_factory=list)
    rearms: int = 0
    latched_by: str | None = None
    watchdog_latch: str | None = None
    pulses_cut_short: int = 0

    def interlock_ok(self) -> bool:
        if self.enable_fails_with is not None:
            raise DeviceFailure(self.enable_fails_with)
        return self.enable_ok

    def fire(self, t_s: float) -> None:
        if self.fail_with is not None:
            raise DeviceFailure(self.fail_with)
        if self.latched_by is not None:
            raise DeviceFailure(f"laser latched off ({self.latched_by}): reset first")
        if not self.enable_ok:
            raise DeviceFailure("laser hardware enable is open: pulse refused")
        self.fired_at_s.append(t_s)

    def keep_alive(self, t_s: float) -> LaserHealth:
        self.fed_at_s.append(t_s)
        return LaserHealth(self.watchdog_latch, self.pulses_cut_short)

    def shut_off(self, reason: str) -> None:
        self.shut_offs.append(reason)
        if self.latched_by is None:
            self.latched_by = reason

    def rearm(self) -> None:
        self.rearms += 1
        self.latched_by = None
        self.watchdog_latch = None


@dataclass
class FakeRig:
    """An Engine on a VirtualClock and the fake devices it drives."""

    engine: Engine
    clock: VirtualClock
    analog_out: FakeAnalogOut
    camera: FakeCamera
    motors: FakeMotorAxes
    laser: FakeLaser

    def require(self, decision: Decision, what: str) -> None:
        assert decision.accepted, f"{what} refused: {decision.reason}"

    def run_until(self, condition: Callable[[], bool], timeout_s: float, what: str) -> float:
        """Step the engine a control period at a time until condition() holds; the instrument time it took.
        AssertionError naming `what` and the state when it does not within timeout_s of instrument time."""
        started_s = self.clock.now_s()
        if not self.engine.run_until(condition, timeout_s, step_s=0.001):
            raise AssertionError(
                f"{what}: not within {timeout_s:g} s (state {self.engine.state.current.value}, "
                f"fault {self.engine.state.state_snapshot().fault_cause})"
            )
        return self.clock.now_s() - started_s

    def bring_to_ready(self) -> None:
        """connect, power on (which homes), and wait for ready."""
        self.require(self.engine.connect(source="test"), "connect")
        self.require(self.engine.power_on(source="test"), "power on")
        self.run_until(lambda: self.engine.state.current is InstrumentState.ready, 2.0, "homing")

    def calibrate(self, seed: int = 1) -> None:
        """Install a synthetic bundle's darkfield (the pipeline) and the identity mapping from mosaic to drive
        (phi 0, scale 1), and show the camera a still tissue image through that bundle: the engine then tracks."""
        darkfield, tissue = bundle_images(self.camera.shape_px, seed)
        self.engine.install_pipeline(darkfield)
        self.engine.install_calibration(
            ProbeCalibration(probe=self.engine.config.probe, created_utc=datetime.now(UTC), phi_deg=0.0, scale=1.0)
        )
        self.camera.show(tissue)


def _hexagonal_cores(shape_px: tuple[int, int], spacing_px: float, radius_px: float) -> np.ndarray:
    """Unit-peak Gaussian cores (sigma 0.22 pitch) on a hexagonal lattice inside a centred disc."""
    rows, cols = shape_px
    centre = np.array([(cols - 1) / 2.0, (rows - 1) / 2.0])
    angle = math.radians(7.0)  # the lattice is never aligned with the sensor
    e1 = spacing_px * np.array([math.cos(angle), math.sin(angle)])
    e2 = spacing_px * np.array([math.cos(angle + math.pi / 3), math.sin(angle + math.pi / 3)])
    n = int(radius_px / spacing_px * 1.3)
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1))
    cores = centre + i.reshape(-1, 1) * e1 + j.reshape(-1, 1) * e2
    cores = cores[np.hypot(*(cores - centre).T) < radius_px]
    impulses = np.zeros(shape_px, np.float64)
    x0, y0 = np.floor(cores[:, 0]).astype(int), np.floor(cores[:, 1]).astype(int)
    fx, fy = cores[:, 0] - x0, cores[:, 1] - y0
    for dx, dy, weight in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(impulses, (y0 + dy, x0 + dx), weight)
    sigma = 0.22 * spacing_px
    return cv2.GaussianBlur(impulses, (0, 0), sigma) * (2 * math.pi * sigma**2)


def bundle_images(shape_px: tuple[int, int], seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic bundle (3 px cores, a disc filling 94 % of the frame's short side) as the camera sees it: the
    darkfield (the cores' own dim glow, probe off the tissue) and a frame of smooth random tissue through it."""
    cores = _hexagonal_cores(shape_px, spacing_px=3.0, radius_px=0.47 * min(shape_px))
    texture = cv2.GaussianBlur(np.random.default_rng(seed).random(shape_px), (0, 0), 6.0)
    texture = (texture - texture.min()) / (texture.max() - texture.min())
    darkfield = np.clip(5.0 + 30.0 * cores, 0, 255).astype(np.uint8)
    tissue = np.clip(5.0 + 30.0 * cores + 180.0 * cores * texture, 0, 255).astype(np.uint8)
    return darkfield, tissue


def fake_engine(
    config: InstrumentConfig | None = None,
    *,
    pixels: np.ndarray | None = None,
    fps: float | None = None,
    settings: EngineSettings | None = None,
) -> FakeRig:
    """A real Engine (VirtualClock, nothing commanded yet) over fake devices; by default on the shipped
    configuration, the camera at the probe's frame rate showing a flat grey image of the probe's camera size."""
    config = config or load_config()
    probe = config.active_probe
    if pixels is None:
        pixels = np.full((probe.camera_px, probe.camera_px), 128, dtype=np.uint8)
    clock = VirtualClock()
    analog_out = FakeAnalogOut()
    camera = FakeCamera(pixels, fps or probe.fps, probe.um_per_camera_px)
    motors = FakeMotorAxes(analog_out, config.actuator.deg_per_v)
    laser = FakeLaser()
    use_one_opencv_thread()
    engine = Engine(config, EngineDevices(analog_out, camera, motors, laser), clock, settings=settings)
    return FakeRig(engine, clock, analog_out, camera, motors, laser)
