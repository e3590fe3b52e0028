"""The console's side of the simulated laser trigger (drivers.sim.laser_hardware): a PulseTrigger over shared memory.

Every request is a field of the shared laser block written by this side only (the request's data first, its
sequence number last), so a console in any process can open the channel by the blocks' names (SimLaserChannel) and
drive it, as the kill test's console process does. A request counts as in effect from the moment it is written:
pulse_running() is True from start_pulse() until the hardware has taken the request and dropped the line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from multiprocessing import resource_tracker

import numpy as np

from drivers.sim.hardware_layout import (
    LASER_ENABLE,
    LASER_EXPIRED,
    LASER_FEED_T,
    LASER_FIELDS,
    LASER_FIRE_ACK,
    LASER_FIRE_PULSE_S,
    LASER_FIRE_SEQ,
    LASER_LINE,
    LASER_PULSE_COUNT,
    LASER_REARM_ACK,
    LASER_REARM_SEQ,
    LASER_STOP_SEQ,
    LASER_WATCHDOG_S,
    MAX_PULSES,
    PULSE_ENDED_BY,
    PULSE_FALL,
    PULSE_FIELDS,
    PULSE_LENGTH,
    PULSE_RISE,
    shared_block,
)
from drivers.sim.laser_hardware import PulseEnd


@dataclass(frozen=True)
class PulseRecord:
    """One pulse as the simulated hardware recorded it, in its own time; fall_s None while the line is high."""

    rise_s: float
    fall_s: float | None
    ended_by: PulseEnd
    requested_s: float

    @property
    def length_s(self) -> float | None:
        return None if self.fall_s is None else self.fall_s - self.rise_s


def pulse_records(laser: np.ndarray, pulses: np.ndarray) -> list[PulseRecord]:
    """The pulses the hardware recorded (the newest MAX_PULSES), oldest first."""
    count = int(laser[LASER_PULSE_COUNT])
    rows = [pulses[i % MAX_PULSES].copy() for i in range(max(0, count - MAX_PULSES), count)]
    return [
        PulseRecord(
            float(row[PULSE_RISE]),
            None if math.isnan(row[PULSE_FALL]) else float(row[PULSE_FALL]),
            PulseEnd(int(row[PULSE_ENDED_BY])),
            float(row[PULSE_LENGTH]),
        )
        for row in rows
    ]


class SimPulseTrigger:
    """The simulated trigger, watchdog and enable input, seen through the shared laser block (a PulseTrigger)."""

    def __init__(self, laser: np.ndarray, watchdog_s: float) -> None:
        self._laser = laser
        laser[LASER_WATCHDOG_S] = watchdog_s

    def enable_closed(self) -> bool:
        return bool(self._laser[LASER_ENABLE] == 1.0)

    def start_pulse(self, pulse_s: float, t_s: float) -> None:
        laser = self._laser
        laser[LASER_FIRE_PULSE_S] = pulse_s
        laser[LASER_FIRE_SEQ] += 1

    def pulse_running(self) -> bool:
        laser = self._laser
        return bool(laser[LASER_FIRE_SEQ] > laser[LASER_FIRE_ACK] or laser[LASER_LINE] == 1.0)

    def stop_pulse(self) -> None:
        self._laser[LASER_STOP_SEQ] += 1

    def feed_watchdog(self, t_s: float) -> None:
        self._laser[LASER_FEED_T] = t_s

    def watchdog_expired(self) -> bool:
        # A re-arm not yet taken by the hardware is in effect: the latch it clears is not reported again.
        laser = self._laser
        return bool(laser[LASER_EXPIRED] == 1.0 and laser[LASER_REARM_SEQ] == laser[LASER_REARM_ACK])

    def rearm_watchdog(self) -> None:
        self._laser[LASER_REARM_SEQ] += 1


@dataclass(frozen=True)
class SimLaserChannel:
    """The names of the simulated hardware's laser blocks: opens the trigger from any process."""

    laser_name: str
    pulses_name: str

    def open(self) -> OpenedLaserChannel:
        return OpenedLaserChannel(self)


class OpenedLaserChannel:
    """The laser blocks attached in this process: the trigger to drive and the hardware's pulse records.

    For a console that is a process of its own (not a multiprocessing child of the blocks' creator): Python 3.11
    registers an attached block with this process's resource tracker, which would remove the block when this
    process ends, killed or not, taking the laser away from the hardware's next console. The blocks are the
    creator's (drivers.sim.hardware_process) to remove, so they are unregistered here at once.
    """

    def __init__(self, channel: SimLaserChannel) -> None:
        self._laser_memory, self.laser = shared_block(channel.laser_name, (LASER_FIELDS,), "float64", create=False)
        self._pulses_memory, self.pulses = shared_block(
            channel.pulses_name, (MAX_PULSES, PULSE_FIELDS), "float64", create=False
        )
        for memory in (self._laser_memory, self._pulses_memory):
            resource_tracker.unregister(memory._name, "shared_memory")  # type: ignore[attr-defined]

    def trigger(self, watchdog_s: float) -> SimPulseTrigger:
        return SimPulseTrigger(self.laser, watchdog_s)

    def pulse_records(self) -> list[PulseRecord]:
        return pulse_records(self.laser, self.pulses)

    def close(self) -> None:
        del self.laser, self.pulses
        self._laser_memory.close()
        self._pulses_memory.close()
