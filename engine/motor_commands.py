"""The motor controllers' own commands (zero the encoders, power on and off, reset a fault), as the engine's gates
and its power-off run them: from the command's thread, never from the control loop (each is a CAN round trip).
A failure never raises out of a command: it comes back as the refusal or fault cause, naming the step."""

from __future__ import annotations

import logging
from collections.abc import Callable

from engine.engine_devices import EngineDevices

log = logging.getLogger(__name__)


class MotorCommands:
    """Reads the motors from the engine's devices each time (a replaced device is the one commanded)."""

    def __init__(self, devices: EngineDevices) -> None:
        self._devices = devices

    def gate_connect(self) -> str | None:
        """The drives are off, so the preloaded tube rests at the mechanism's centre: that is the encoders' zero."""
        return self._run("zeroing the encoders", self._devices.motors.home)

    def gate_power_on(self) -> str | None:
        failure = self._run("power on", self._devices.motors.power_on)
        if failure is not None:
            self._run("power off", self._devices.motors.power_off)  # a drive that did come on goes off
        return failure

    def gate_reset(self) -> str | None:
        return self._run("fault reset", self._devices.motors.reset_fault) or self._run(
            "power off", self._devices.motors.power_off
        )

    def power_off(self) -> str | None:
        return self._run("power off", self._devices.motors.power_off)

    def _run(self, what: str, command: Callable[[], None]) -> str | None:
        """Run one motor-controller command; None, or the failure as a refusal or fault cause naming it."""
        try:
            command()
        except Exception as error:  # any driver failure, named; never an exception out of a command
            log.warning("motors: %s failed: %s", what, error)
            return f"motors: {what} failed: {error}"
        return None
