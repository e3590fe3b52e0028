"""NI-DAQmx drivers for the PCIe-6321: the motor controllers' analog setpoints and the laser's hardware-enable
input (the laser's hardware-timed trigger and its watchdog are drivers.daq.nidaq_laser).

nidaqmx is the optional `ni` extra and needs NI's own NI-DAQmx driver underneath (the Python package imports without
it; creating a Task then raises DaqNotFoundError). It is imported only when a device is opened, so the simulated
instrument needs neither, and every way opening can fail (package missing, driver missing, device or channel
missing) becomes one DaqUnavailableError whose message is a single line saying what is missing.

Every task here is on-demand (software-timed): a write is applied when it arrives and the control loop supplies the
1 kHz pacing (RatesConfig.daq_hz); an on-demand update takes tens of microseconds on the 6321, well inside a tick.
Writes and reads are bounded by DaqConfig.io_timeout_s so a stalled card is an error, not a frozen control loop.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.daq.config import DaqConfig
from drivers.daq.setpoint_limits import limit_setpoints_v, output_limit_v
from engine.config import ActuatorConfig

PACKAGE_MISSING_MESSAGE = "NI-DAQmx not installed: pip install endoscan[ni] and install NI-DAQmx"
DRIVER_MISSING_MESSAGE = (
    "NI-DAQmx driver not found (the nidaqmx Python package is installed): install NI-DAQmx from ni.com"
)


class DaqUnavailableError(RuntimeError):
    """The DAQ cannot be opened; the message is one line naming what is missing."""


def one_line(message: str) -> str:
    """NI's messages span several lines (description, device, task, status code); the CLI shows one."""
    return " ".join(message.split())


def open_task(what: str, add_channels: Callable[[Any], None], start: bool = True) -> Any:
    """An NI-DAQmx task holding the channels add_channels creates (and configures), started unless start is False
    (a task whose start is an action, as the laser's pulse is), or DaqUnavailableError naming `what`.

    The task is Any: nidaqmx is an optional extra and is not type-checked here.
    """
    try:
        import nidaqmx
    except ImportError as exc:
        raise DaqUnavailableError(PACKAGE_MISSING_MESSAGE) from exc
    try:
        task = nidaqmx.Task()
    except nidaqmx.errors.DaqNotFoundError as exc:
        raise DaqUnavailableError(DRIVER_MISSING_MESSAGE) from exc
    except nidaqmx.errors.Error as exc:
        raise DaqUnavailableError(f"NI-DAQmx cannot create a task: {one_line(str(exc))}") from exc
    try:
        add_channels(task)
        if start:
            task.start()
        else:
            task.control(nidaqmx.constants.TaskMode.TASK_COMMIT)  # reserved and checked now, not at the first pulse
    except nidaqmx.errors.Error as exc:
        task.close()
        raise DaqUnavailableError(f"NI-DAQmx cannot open {what}: {one_line(str(exc))}") from exc
    return task


class NiAnalogOut:
    """The two analog outputs wired to the motor controllers' analog set-value inputs (an AnalogOut)."""

    def __init__(self, daq: DaqConfig, actuator: ActuatorConfig) -> None:
        # The channel range is the clamp itself, so NI-DAQmx also refuses anything beyond it.
        self._limit_v = output_limit_v(actuator)
        channels = f"{daq.motor1_ao},{daq.motor2_ao}"
        self._task = open_task(
            f"analog outputs {channels}",
            lambda task: task.ao_channels.add_ao_voltage_chan(channels, min_val=-self._limit_v, max_val=self._limit_v),
        )
        from nidaqmx.stream_writers import AnalogMultiChannelWriter

        self._writer = AnalogMultiChannelWriter(self._task.out_stream)
        self._timeout_s = daq.io_timeout_s
        self._sample_v = np.zeros(2)
        self.last_v: tuple[float, float] = (0.0, 0.0)
        self._config = (daq, actuator)
        self._released = False
        self.write_v(0.0, 0.0, 0.0)

    def write_v(self, v1_v: float, v2_v: float, t_s: float) -> None:
        """Apply both setpoints now (on-demand); t_s is the control tick they belong to."""
        if self._released:
            raise RuntimeError("the analog outputs were released (closed, or handed over to the control loop)")
        v1, v2 = limit_setpoints_v(v1_v, v2_v, self._limit_v)
        self._sample_v[0], self._sample_v[1] = v1, v2
        self._writer.write_one_sample(self._sample_v, timeout=self._timeout_s)
        self.last_v = (v1, v2)

    def hand_over(self) -> NiAnalogOutOpener:
        """Release the channels (at 0 V: the engine hands over before anything moves) for the control loop's process,
        which opens them again: NI-DAQmx reserves a channel for one task at a time."""
        self.close()
        return NiAnalogOutOpener(*self._config)

    def close(self) -> None:
        """Leave both controllers at 0 V (the centred tube) before releasing the channels."""
        if self._released:
            return
        try:
            self.write_v(0.0, 0.0, 0.0)
        finally:
            self._released = True
            self._task.close()


@dataclass(frozen=True)
class NiAnalogOutOpener:
    """Opens the analog outputs again in another process (an AnalogOutOpener)."""

    daq: DaqConfig
    actuator: ActuatorConfig

    def open(self) -> NiAnalogOut:
        return NiAnalogOut(self.daq, self.actuator)


class NiDigitalIn:
    """One on-demand digital input line (a DigitalIn): the laser's hardware enable, polarity from the wiring."""

    def __init__(self, line: str, active_high: bool, read_timeout_s: float) -> None:
        self._task = open_task(f"digital input {line}", lambda task: task.di_channels.add_di_chan(line))
        from nidaqmx.stream_readers import DigitalSingleChannelReader

        self._reader = DigitalSingleChannelReader(self._task.in_stream)
        self._active_high = active_high
        self._timeout_s = read_timeout_s

    def read(self) -> bool:
        return bool(self._reader.read_one_sample_one_line(timeout=self._timeout_s)) == self._active_high

    def close(self) -> None:
        self._task.close()
