"""The laser's trigger on the PCIe-6321, timed and guarded by the card itself (a PulseTrigger).

  - The pulse: a counter output task (DaqConfig.laser_counter) generating exactly one pulse, high for pulse_s
    (co_channels.add_co_pulse_chan_time, idle low), finite implicit timing of one sample, its output routed to the
    terminal wired to the laser's trigger (DaqConfig.laser_trigger_terminal). start_pulse() starts the task and
    returns; the counter drops the line after pulse_s counted on the card's 100 MHz time base, so no scheduler can
    stretch the pulse. Stopping the task returns the output to its idle (low) state at once.
  - The watchdog: a DAQmx watchdog task on the device (nidaqmx.system.WatchdogTask, timeout watchdog_s) whose
    expiration state drives the counter's output low. feed_watchdog() resets its timer (control RESET_TIMER); a
    console that is killed or hangs stops resetting it, and on expiry the card holds the trigger low until
    rearm_watchdog() (control CLEAR_EXPIRATION), whatever the computer does.
  - The enable input: the laser's hardware enable on a digital input (drivers.daq.nidaq.NiDigitalIn).

nidaqmx is imported only here and only when the trigger is opened, as in drivers.daq.nidaq; every way opening fails
is one DaqUnavailableError line. Not run on the development machines (no card); its semantics are the simulated
hardware's (drivers.sim.laser_hardware), which the tests exercise.
"""

from __future__ import annotations

from typing import Any

from drivers.daq.config import DaqConfig
from drivers.daq.nidaq import PACKAGE_MISSING_MESSAGE, DaqUnavailableError, NiDigitalIn, one_line, open_task

_LOW_TIME_S = 0.001
"""The counter's low time; with one finite sample it only sets the (unused) period after the pulse."""
_INITIAL_DELAY_S = 0.0
"""The pulse starts as soon as the task does (the counter's minimum of two time-base ticks)."""


def _nidaqmx() -> Any:
    try:
        import nidaqmx
    except ImportError as exc:
        raise DaqUnavailableError(PACKAGE_MISSING_MESSAGE) from exc
    return nidaqmx


class NiPulseTrigger:
    """The counter that times the pulse, the watchdog that guards it and the enable input (a PulseTrigger)."""

    def __init__(self, daq: DaqConfig, pulse_s: float, watchdog_s: float) -> None:
        nidaqmx = _nidaqmx()
        from nidaqmx.constants import AcquisitionType, Level

        def add_pulse(task: Any) -> None:
            channel = task.co_channels.add_co_pulse_chan_time(
                daq.laser_counter,
                idle_state=Level.LOW,
                initial_delay=_INITIAL_DELAY_S,
                low_time=_LOW_TIME_S,
                high_time=pulse_s,
            )
            channel.co_pulse_term = daq.laser_trigger_terminal
            task.timing.cfg_implicit_timing(sample_mode=AcquisitionType.FINITE, samps_per_chan=1)

        self._pulse_s = pulse_s
        self._pulse = open_task(f"laser counter {daq.laser_counter}", add_pulse, start=False)
        self._started = False
        try:
            self._enable = NiDigitalIn(daq.laser_enable_line, daq.laser_enable_active_high, daq.io_timeout_s)
            self._watchdog = self._open_watchdog(nidaqmx, daq, watchdog_s)
        except BaseException:
            self._pulse.close()
            raise

    @staticmethod
    def _open_watchdog(nidaqmx: Any, daq: DaqConfig, watchdog_s: float) -> Any:
        from nidaqmx.constants import WatchdogCOExpirState
        from nidaqmx.system.watchdog import COExpirationState, WatchdogTask

        device = daq.laser_counter.split("/")[0]
        try:
            watchdog = WatchdogTask(device, timeout=watchdog_s)
        except nidaqmx.errors.Error as exc:
            raise DaqUnavailableError(f"NI-DAQmx cannot open the watchdog of {device}: {one_line(str(exc))}") from exc
        try:
            watchdog.cfg_watchdog_co_expir_states(
                [COExpirationState(physical_channel=daq.laser_counter, expiration_state=WatchdogCOExpirState.LOW)]
            )
            watchdog.start()
        except nidaqmx.errors.Error as exc:
            watchdog.close()
            raise DaqUnavailableError(f"NI-DAQmx cannot start the watchdog of {device}: {one_line(str(exc))}") from exc
        return watchdog

    def enable_closed(self) -> bool:
        return self._enable.read()

    def start_pulse(self, pulse_s: float, t_s: float) -> None:
        if pulse_s != self._pulse_s:
            raise ValueError(f"the counter times {self._pulse_s * 1000:g} ms pulses, not {pulse_s * 1000:g} ms")
        if self._started:
            self._pulse.stop()  # a finished finite task is stopped before it can start again
        self._pulse.start()
        self._started = True

    def pulse_running(self) -> bool:
        return self._started and not self._pulse.is_task_done()

    def stop_pulse(self) -> None:
        if self._started:
            self._pulse.stop()
            self._started = False

    def feed_watchdog(self, t_s: float) -> None:
        from nidaqmx.constants import WDTTaskAction

        self._watchdog.control(WDTTaskAction.RESET_TIMER)

    def watchdog_expired(self) -> bool:
        return bool(self._watchdog.expired)

    def rearm_watchdog(self) -> None:
        from nidaqmx.constants import WDTTaskAction

        self._watchdog.control(WDTTaskAction.CLEAR_EXPIRATION)

    def close(self) -> None:
        """Trigger low (the counter stopped) before anything is released; the watchdog last."""
        try:
            self.stop_pulse()
        finally:
            self._pulse.close()
            self._enable.close()
            self._watchdog.close()
