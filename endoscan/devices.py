"""The composition root's device wiring: each device the engine drives, built from config.devices.

The engine sees only its ports (engine.ports); which driver stands behind each one is data
(endoscan.configuration.DevicesConfig). Devices of backend "sim" all come from one simulated instrument, built the
first time one of them is asked for: in this process on a VirtualClock (deterministic, faster than real time), as
separate hardware in its own process on a RealClock (live). Its motors are simulated Faulhaber controllers behind the
real CANopen master on a python-can virtual bus (drivers.sim.instrument), so "sim" and "canopen" run the same driver.
Every other backend is the real driver.

A device that cannot be opened (driver package missing, camera absent, CAN interface missing, a controller that does
not come up) raises DeviceUnavailable, whose message is one line naming the device, its backend and the cause, so
the command line can report it without a traceback.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field

from drivers.cameras.config import make_camera
from drivers.cameras.errors import CameraUnavailableError
from drivers.canopen.faulhaber_master import CanopenFault, FaulhaberMotors, FaultHandler
from drivers.daq.nidaq import DaqUnavailableError, NiAnalogOut
from drivers.daq.nidaq_laser import NiPulseTrigger
from drivers.laser.daq_trigger import DaqTriggerLaser
from drivers.recorded_frames import RecordingError
from drivers.sim.instrument import SimInstrument, build_sim_instrument, start_sim_hardware
from drivers.sim.tissue import PhantomError
from endoscan.configuration import Backend, EndoscanConfig
from engine.clock import Clock, RealClock, VirtualClock
from engine.engine_devices import EngineDevices
from engine.ports import AnalogOut, Camera, Laser, MotorAxes

log = logging.getLogger(__name__)

#: The failures that mean "this device is not there or not usable", as opposed to a bug.
_UNAVAILABLE_ERRORS = (DaqUnavailableError, CameraUnavailableError, RecordingError, CanopenFault, PhantomError)

#: How long closing the laser waits for a pulse in progress to end before its lines are released.
_PULSE_END_MARGIN_S = 0.5


class DeviceUnavailable(Exception):
    """A configured device that cannot be opened; str() is one line: "device (backend): cause"."""

    def __init__(self, device: str, backend: Backend, cause: str) -> None:
        self.device = device
        self.backend = backend
        self.cause = cause
        super().__init__(f"{device} ({backend.value}): {cause}")


def _one_line(message: str) -> str:
    return " ".join(message.split())


class DeviceBuilder:
    """Opens the configured devices one at a time and closes everything it opened, newest first.

    Opening one device at a time lets a diagnostic report each device on its own; open_devices() opens all four.
    """

    def __init__(self, config: EndoscanConfig, clock: Clock, on_motor_fault: FaultHandler | None = None) -> None:
        self.config = config
        self.clock = clock
        self._on_motor_fault = on_motor_fault
        self._stack = ExitStack()
        self._sim: SimInstrument | None = None

    @contextmanager
    def _opening(self, device: str) -> Iterator[Backend]:
        backend: Backend = getattr(self.config.devices, device)
        try:
            yield backend
        except _UNAVAILABLE_ERRORS as error:
            raise DeviceUnavailable(device, backend, _one_line(str(error))) from error

    @property
    def simulated(self) -> SimInstrument | None:
        """The simulated instrument if a "sim" device has been opened, else None."""
        return self._sim

    def sim(self) -> SimInstrument:
        """The simulated instrument behind every "sim" device (built on first use, its motor controllers up)."""
        if self._sim is None:
            try:
                if isinstance(self.clock, VirtualClock):
                    self._sim = build_sim_instrument(self.config, self.config.simulation, self.config.can)
                elif isinstance(self.clock, RealClock):
                    self._sim = start_sim_hardware(self.config, self.config.simulation, self.config.can, self.clock)
                else:
                    raise TypeError(
                        f"the simulated instrument runs on a VirtualClock or a RealClock, not "
                        f"{type(self.clock).__name__}"
                    )
            except _UNAVAILABLE_ERRORS as error:
                raise DeviceUnavailable("simulated instrument", Backend.SIM, _one_line(str(error))) from error
            self._stack.callback(self._sim.close)
        return self._sim

    def analog_out(self) -> AnalogOut:
        with self._opening("daq") as backend:
            if backend is Backend.SIM:
                return self.sim().analog_out
            analog_out = NiAnalogOut(self.config.daq, self.config.actuator)
            self._stack.callback(analog_out.close)
            return analog_out

    def motors(self) -> MotorAxes:
        """The motor controllers, brought up over CANopen with their power stages off."""
        with self._opening("motors") as backend:
            if backend is Backend.SIM:
                return self.sim().motors
            return self.faulhaber_motors()

    def motor_master(self) -> FaulhaberMotors:
        """The CANopen master behind the motors, for diagnostics: the simulated instrument's, or the real bus's."""
        with self._opening("motors") as backend:
            if backend is Backend.SIM:
                return self.sim().motors.master
            return self.faulhaber_motors()

    def faulhaber_motors(self) -> FaulhaberMotors:
        """The CANopen master on the configured interface, started (the controllers up, power stages off)."""
        with self._opening("motors"):
            if not isinstance(self.clock, RealClock):
                raise DeviceUnavailable(
                    "motors",
                    Backend.CANOPEN,
                    f"real motor controllers run on the real clock, not a {type(self.clock).__name__}",
                )
            motors = FaulhaberMotors(self.config, self.config.can, on_fault=self._on_motor_fault, clock=self.clock)
            motors.start()
            self._stack.callback(motors.close)
            return motors

    def camera(self) -> Camera:
        with self._opening("camera") as backend:
            if backend is Backend.SIM:
                return self.sim().camera
            camera = make_camera(self.config.camera, self.clock, self.config.active_probe.um_per_camera_px)
            # Replayed recordings hold no device; live cameras release theirs.
            close = getattr(camera, "close", None)
            if close is not None:
                self._stack.callback(close)
            return camera

    def laser(self) -> Laser:
        with self._opening("laser") as backend:
            if backend is Backend.SIM:
                return self.sim().laser
            laser_config = self.config.laser
            trigger = NiPulseTrigger(self.config.daq, laser_config.pulse_ms / 1000.0, laser_config.watchdog_ms / 1000.0)
            self._stack.callback(trigger.close)
            laser = DaqTriggerLaser(trigger, laser_config)
            # Runs first on close: the trigger line is released only once a pulse in progress has ended.
            self._stack.callback(laser.wait_pulse_end, self.config.laser.pulse_ms / 1000.0 + _PULSE_END_MARGIN_S)
            return laser

    def close(self) -> None:
        self._stack.close()


@dataclass
class InstrumentDevices(EngineDevices):
    """The engine's devices and the builder that opened them (and closes them)."""

    builder: DeviceBuilder = field(repr=False, kw_only=True)

    @property
    def sim(self) -> SimInstrument | None:
        """The simulated instrument when any device is "sim": its operator and ground truth are for tools and
        tests, never for the engine."""
        return self.builder.simulated

    def close(self) -> None:
        self.builder.close()


def open_devices(config: EndoscanConfig, clock: Clock, on_motor_fault: FaultHandler | None = None) -> InstrumentDevices:
    """All four configured devices, opened; DeviceUnavailable (after closing what was opened) if one cannot be."""
    builder = DeviceBuilder(config, clock, on_motor_fault)
    try:
        return InstrumentDevices(
            analog_out=builder.analog_out(),
            camera=builder.camera(),
            motors=builder.motors(),
            laser=builder.laser(),
            builder=builder,
        )
    except BaseException:
        builder.close()
        raise
