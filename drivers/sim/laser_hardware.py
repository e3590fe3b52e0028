"""The simulated laser trigger as hardware: a counter that times each pulse, a watchdog, the hardware-enable input.

This runs in the simulated hardware's process (drivers.sim.hardware_main), stepped by its loop, and models what the
PCIe-6321 does for the real laser (drivers.daq.nidaq_laser): the console only asks for a pulse of N seconds; the
counter raises the trigger and drops it N seconds later on the hardware's own time base, so no scheduling in the
console or in this process's loop can stretch it. Each edge is stamped on that time base (the clock shared with
the engine, quantised to TIMEBASE_S), not at the loop iteration that noticed it: a loop running late applies the edge
late in its bookkeeping, never in the pulse's recorded length, as a counter's output does not wait for software.

The watchdog runs once the console has armed it (a timeout) and fed it: if no feed newer than the timeout arrives,
it expires at the newest feed's time + the timeout, the trigger goes low then (a pulse in progress ends there) and
the laser stays latched off until the console re-arms it. A feed carries the console's own time (the shared clock),
so a late loop here does not mistake its own delay for a silent console.

The enable input gates the pulse in hardware: opening it during a pulse ends the pulse when this process sees the
change, and a fire request while it is open, while the watchdog has the laser latched off or during a pulse is
refused (and counted). Every pulse is kept in a record ring: rise, fall, what ended it and the length asked for.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from enum import IntEnum

import numpy as np

from drivers.sim.hardware_layout import (
    LASER_ENABLE,
    LASER_EXPIRED,
    LASER_EXPIRED_AT_S,
    LASER_FEED_T,
    LASER_FIRE_ACK,
    LASER_FIRE_PULSE_S,
    LASER_FIRE_SEQ,
    LASER_LINE,
    LASER_MAX_FEED_AGE_S,
    LASER_PULSE_COUNT,
    LASER_REARM_ACK,
    LASER_REARM_SEQ,
    LASER_REFUSED,
    LASER_STOP_ACK,
    LASER_STOP_SEQ,
    LASER_WATCHDOG_S,
    MAX_PULSES,
    PULSE_ENDED_BY,
    PULSE_FALL,
    PULSE_LENGTH,
    PULSE_RISE,
)

TIMEBASE_S = 1e-6
"""The simulated counter's time base: every edge falls on a multiple of it (the 6321's counters count 100 MHz)."""


class PulseEnd(IntEnum):
    """What ended a pulse, as the pulse record keeps it."""

    high = 0
    counter = 1
    enable_opened = 2
    watchdog = 3
    console_stop = 4


def on_timebase(t_s: float) -> float:
    """t_s on the counter's time base."""
    return round(t_s / TIMEBASE_S) * TIMEBASE_S


class SimLaserHardware:
    """The laser trigger's hardware state in the shared block `laser` and its pulse records in `pulses`.

    on_pulse(rise_s, pulse_s) is called at each rising edge (the world marks the tissue there).
    """

    def __init__(self, laser: np.ndarray, pulses: np.ndarray, on_pulse: Callable[[float, float], None]) -> None:
        self._laser = laser
        self._pulses = pulses
        self._on_pulse = on_pulse
        self._last_feed_s = -math.inf
        self._fall_at_s: float | None = None
        laser[LASER_ENABLE] = 1.0

    def set_enable(self, closed: bool, now_s: float) -> None:
        """The hardware-enable input changed (the operator's key, a door switch): opening it ends a pulse at once."""
        self._laser[LASER_ENABLE] = 1.0 if closed else 0.0
        if not closed and self._fall_at_s is not None:
            self._fall(on_timebase(now_s), PulseEnd.enable_opened)

    def step(self, now_s: float) -> None:
        """Apply what happened up to now_s: feeds, edges that came due, the watchdog, the console's requests."""
        laser = self._laser
        feed_s = float(laser[LASER_FEED_T])
        if math.isfinite(feed_s):  # NaN until the console's first feed: the watchdog runs from then on
            self._last_feed_s = max(self._last_feed_s, min(feed_s, now_s))
        if laser[LASER_REARM_SEQ] > laser[LASER_REARM_ACK]:
            # A console that re-arms is alive: the watchdog counts afresh from now.
            laser[LASER_EXPIRED] = 0.0
            self._last_feed_s = max(self._last_feed_s, now_s)
            laser[LASER_REARM_ACK] = laser[LASER_REARM_SEQ]
        watchdog_s = float(laser[LASER_WATCHDOG_S])
        running = watchdog_s > 0 and math.isfinite(self._last_feed_s)  # armed by the console and fed once
        expiry_s = self._last_feed_s + watchdog_s if running else math.inf
        if running and laser[LASER_EXPIRED] == 0.0:
            # What the watchdog compares with its timeout; a late step of this loop reads a newer feed first, so
            # only the console's own silence shows here.
            laser[LASER_MAX_FEED_AGE_S] = max(laser[LASER_MAX_FEED_AGE_S], now_s - self._last_feed_s)
        if self._fall_at_s is not None and self._fall_at_s <= min(now_s, expiry_s):
            self._fall(self._fall_at_s, PulseEnd.counter)
        if laser[LASER_EXPIRED] == 0.0 and now_s >= expiry_s:
            laser[LASER_EXPIRED] = 1.0
            laser[LASER_EXPIRED_AT_S] = on_timebase(expiry_s)
            if self._fall_at_s is not None:
                self._fall(on_timebase(expiry_s), PulseEnd.watchdog)
        if laser[LASER_STOP_SEQ] > laser[LASER_STOP_ACK]:
            if self._fall_at_s is not None:
                self._fall(on_timebase(now_s), PulseEnd.console_stop)
            laser[LASER_STOP_ACK] = laser[LASER_STOP_SEQ]
        if laser[LASER_FIRE_SEQ] > laser[LASER_FIRE_ACK]:
            pulse_s = float(laser[LASER_FIRE_PULSE_S])
            laser[LASER_FIRE_ACK] = laser[LASER_FIRE_SEQ]
            if laser[LASER_EXPIRED] == 1.0 or laser[LASER_ENABLE] == 0.0 or self._fall_at_s is not None:
                laser[LASER_REFUSED] += 1
            else:
                self._rise(on_timebase(now_s), pulse_s)

    def _rise(self, rise_s: float, pulse_s: float) -> None:
        index = int(self._laser[LASER_PULSE_COUNT])
        record = self._pulses[index % MAX_PULSES]
        record[PULSE_RISE], record[PULSE_FALL] = rise_s, math.nan
        record[PULSE_ENDED_BY], record[PULSE_LENGTH] = PulseEnd.high, pulse_s
        self._fall_at_s = rise_s + round(pulse_s / TIMEBASE_S) * TIMEBASE_S
        self._laser[LASER_LINE] = 1.0
        self._on_pulse(rise_s, pulse_s)
        self._laser[LASER_PULSE_COUNT] = index + 1  # published last: a reader sees the pulse and its mark

    def _fall(self, fall_s: float, ended_by: PulseEnd) -> None:
        record = self._pulses[(int(self._laser[LASER_PULSE_COUNT]) - 1) % MAX_PULSES]
        record[PULSE_FALL], record[PULSE_ENDED_BY] = fall_s, ended_by
        self._fall_at_s = None
        self._laser[LASER_LINE] = 0.0
