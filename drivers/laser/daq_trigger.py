"""The CO2 laser (OmniGuide, super pulse) fired through the DAQ's trigger output and gated by its hardware enable.

The laser emits while its trigger input is high, so the pulse delivered is the time the trigger stays high: exactly
one pulse of LaserConfig.pulse_ms per fire(), never longer. The pulse is timed by the hardware (a PulseTrigger: on
the PCIe-6321 a counter generating one pulse, in simulation the simulated hardware's process), so no scheduler can
stretch it: fire() asks for the pulse and returns at once.

keep_alive(), called from every control tick, feeds the hardware watchdog (LaserConfig.watchdog_ms): a console
that is killed or hangs stops feeding it, and the hardware drives the trigger low and latches the laser off until
rearm(). It also checks the enable input during a pulse: an open input ends the pulse at once (the hardware gates
it too) and the pulse is counted as cut short, for the engine to report. shut_off() is the engine's fault and e-stop
path: trigger low now, firing refused until rearm().
"""

from __future__ import annotations

import logging
import threading
import time

from drivers.laser.pulse_trigger import PulseTrigger
from engine.config import LaserConfig
from engine.ports import LaserHealth

logger = logging.getLogger(__name__)

_PULSE_END_POLL_S = 0.002


class LaserRefusedError(RuntimeError):
    """fire() refused: latched off, the hardware enable is open, or a pulse is in progress."""


class DaqTriggerLaser:
    """A Laser whose single super pulse is a hardware-timed pulse on the trigger line."""

    def __init__(self, trigger: PulseTrigger, laser: LaserConfig) -> None:
        self._trigger = trigger
        self._pulse_s = laser.pulse_ms / 1000.0
        self._watchdog_s = laser.watchdog_ms / 1000.0
        self._lock = threading.Lock()
        self._latched_by: str | None = None
        self._pulse_open = False
        self._pulses_cut_short = 0
        self.pulses_fired = 0

    def interlock_ok(self) -> bool:
        return self._trigger.enable_closed()

    @property
    def pulse_in_progress(self) -> bool:
        return self._trigger.pulse_running()

    def fire(self, t_s: float) -> None:
        """Start one pulse at t_s and return without waiting for it to end."""
        with self._lock:
            refusal = self._latch_reason_locked()
            if refusal is not None:
                raise LaserRefusedError(f"laser latched off ({refusal}): reset first")
            if self._trigger.pulse_running():
                raise LaserRefusedError("a laser pulse is in progress: second pulse refused")
            if not self._trigger.enable_closed():
                raise LaserRefusedError("laser hardware enable is open: pulse refused")
            self._trigger.start_pulse(self._pulse_s, t_s)
            self._pulse_open = True
            self.pulses_fired += 1

    def keep_alive(self, t_s: float) -> LaserHealth:
        self._trigger.feed_watchdog(t_s)
        with self._lock:
            if self._pulse_open:
                if not self._trigger.enable_closed():
                    self._trigger.stop_pulse()
                    self._pulse_open = False
                    self._pulses_cut_short += 1
                    logger.warning("laser pulse cut short: the hardware enable opened during it")
                elif not self._trigger.pulse_running():
                    self._pulse_open = False
            return LaserHealth(self._watchdog_latch(), self._pulses_cut_short)

    def shut_off(self, reason: str) -> None:
        with self._lock:
            self._trigger.stop_pulse()
            self._pulse_open = False
            if self._latched_by is None:
                self._latched_by = reason
                logger.warning("laser trigger dropped and latched off: %s", reason)

    def rearm(self) -> None:
        with self._lock:
            self._trigger.rearm_watchdog()
            self._latched_by = None

    def wait_pulse_end(self, timeout_s: float) -> bool:
        """Block until the pulse in progress (if any) has ended; False if it is still running after timeout_s."""
        deadline_s = time.monotonic() + timeout_s
        while self._trigger.pulse_running():
            if time.monotonic() > deadline_s:
                return False
            time.sleep(_PULSE_END_POLL_S)
        return True

    def _latch_reason_locked(self) -> str | None:
        return self._latched_by if self._latched_by is not None else self._watchdog_latch()

    def _watchdog_latch(self) -> str | None:
        if self._trigger.watchdog_expired():
            return f"the trigger's watchdog expired: no keep-alive for {self._watchdog_s * 1000:.0f} ms"
        return None
