"""The CO2 laser (OmniGuide, super pulse) fired through a DAQ digital line and gated by its hardware enable input.

The laser emits while its trigger input is high, so the pulse delivered is the time the line stays high: exactly
one pulse of LaserConfig.pulse_ms per fire(), never longer. fire() raises the line and returns at once (the 1 kHz
control loop cannot wait 40 ms); a dedicated watchdog thread, started before the rising edge so that nothing the
caller does afterwards can stop it, drives the line low at rise + pulse_ms by perf_counter. It also drops the line at
once when the rising write reports an error (the card may have raised the line anyway), forces it low at the
deadline when the rising write is still blocked, and retries a failed falling write; if the line still cannot be
driven low, firing is disabled (faulted) until the laser object is rebuilt.

A software-timed falling edge is late by the scheduler's latency: the watchdog sleeps, then spins over the last
millisecond, which puts the edge within microseconds of the deadline on an idle machine, but a busy CPU can still
delay it. On the PCIe-6321 the exact alternative is a hardware-timed pulse: a counter output task (nidaqmx
co_channels.add_co_pulse_chan_time with high_time = pulse_ms, timing.cfg_implicit_timing finite with one sample) on
ctr0, whose output terminal (PFI12 by default) is wired to the laser trigger; the counter then bounds the pulse in
hardware, independent of the computer's scheduling.

The watchdog thread is not a daemon: an interpreter shutting down mid-pulse waits (at most one pulse) for the line
to go low rather than leaving the laser triggered.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

from engine.config import LaserConfig
from engine.ports import DigitalIn, DigitalOut

logger = logging.getLogger(__name__)

# A failed falling write is retried this many times, this far apart, before firing is disabled.
_FALL_ATTEMPTS = 5
_FALL_RETRY_INTERVAL_S = 0.001
# The falling edge is timed by a busy wait over this last part of the pulse.
_SPIN_S = 0.001


class LaserRefusedError(RuntimeError):
    """fire() refused: the hardware enable is open, a pulse is in progress, or the trigger line is faulted."""


@dataclass
class _Rise:
    """The rising edge as the watchdog sees it: when its write started and whether it succeeded."""

    t_s: float
    perf_s: float = 0.0
    written: bool = False
    started: threading.Event = field(default_factory=threading.Event)
    done: threading.Event = field(default_factory=threading.Event)


def _sleep_until(deadline_perf_s: float) -> None:
    """Sleep to within _SPIN_S of the deadline, then spin: a sleep wakes up to a few hundred microseconds late, the
    spin within a few microseconds, and one millisecond of busy CPU per laser pulse costs nothing."""
    while (remaining_s := deadline_perf_s - _SPIN_S - time.perf_counter()) > 0:
        time.sleep(remaining_s)
    while time.perf_counter() < deadline_perf_s:
        pass


class DaqTriggerLaser:
    """A Laser whose single super pulse is the trigger line held high for pulse_ms."""

    def __init__(self, trigger: DigitalOut, enable: DigitalIn, laser: LaserConfig) -> None:
        self._trigger = trigger
        self._enable = enable
        self._pulse_s = laser.pulse_ms / 1000.0
        self._lock = threading.Lock()
        self._watchdog: threading.Thread | None = None
        self._faulted = False
        self.pulses_fired = 0

    def interlock_ok(self) -> bool:
        return self._enable.read()

    @property
    def pulse_in_progress(self) -> bool:
        watchdog = self._watchdog
        return watchdog is not None and watchdog.is_alive()

    @property
    def faulted(self) -> bool:
        """True once the trigger line could not be driven low: the laser refuses to fire again."""
        return self._faulted

    def fire(self, t_s: float) -> None:
        """Start one pulse at t_s and return without waiting for it to end."""
        with self._lock:
            if self._faulted:
                raise LaserRefusedError("laser trigger line could not be driven low earlier: firing disabled")
            if self.pulse_in_progress:
                raise LaserRefusedError("a laser pulse is in progress: second pulse refused")
            if not self._enable.read():
                raise LaserRefusedError("laser hardware enable is open: pulse refused")
            rise = _Rise(t_s=t_s)
            watchdog = threading.Thread(target=self._end_pulse, args=(rise,), name="laser-pulse-watchdog")
            watchdog.start()
            self._watchdog = watchdog
            # The pulse is timed from just before the write, so the line is never high for longer than pulse_s
            # plus the falling edge's latency.
            rise.perf_s = time.perf_counter()
            rise.started.set()
            try:
                self._trigger.set_line(True, t_s)
                rise.written = True
                self.pulses_fired += 1
            finally:
                rise.done.set()

    def wait_pulse_end(self, timeout_s: float) -> bool:
        """Block until the pulse in progress (if any) has ended; False if it is still running after timeout_s."""
        watchdog = self._watchdog
        if watchdog is not None:
            watchdog.join(timeout_s)
        return not self.pulse_in_progress

    def _end_pulse(self, rise: _Rise) -> None:
        rise.started.wait()
        deadline_perf_s = rise.perf_s + self._pulse_s
        finished = rise.done.wait(max(0.0, deadline_perf_s - time.perf_counter()))
        if finished and rise.written:
            _sleep_until(deadline_perf_s)
        self._drive_low(rise)
        if not finished:
            # The rising write was still blocked at the deadline: if it lands later it must not leave the line high.
            rise.done.wait()
            self._drive_low(rise)

    def _drive_low(self, rise: _Rise) -> None:
        for attempt in range(1, _FALL_ATTEMPTS + 1):
            try:
                self._trigger.set_line(False, rise.t_s + (time.perf_counter() - rise.perf_s))
                return
            except Exception:
                # Whatever the card reports, the line must still be driven low: log and retry.
                logger.exception("laser trigger line did not go low (attempt %d of %d)", attempt, _FALL_ATTEMPTS)
            time.sleep(_FALL_RETRY_INTERVAL_S)
        with self._lock:
            self._faulted = True
        logger.critical("laser trigger line could not be driven low after %d attempts: firing disabled", _FALL_ATTEMPTS)
