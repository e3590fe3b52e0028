"""DaqTriggerLaser on simulated lines: one pulse of the configured length per fire(), measured edge to edge."""

from __future__ import annotations

import threading

import pytest

from drivers.daq.sim import SimDaqWriteError, SimDigitalIn, SimDigitalOut
from drivers.laser.daq_trigger import DaqTriggerLaser, LaserRefusedError
from engine.config import LaserConfig

PULSE_S = 0.040
# The falling edge lands within microseconds of the deadline on an idle machine; on a shared, overloaded one the
# scheduler can delay it by several milliseconds, never advance it (the rise is stamped just before its write).
EARLY_SLACK_S = 0.0005
LATE_SLACK_S = 0.015


def _assert_pulse_length(width_s: float) -> None:
    assert PULSE_S - EARLY_SLACK_S <= width_s <= PULSE_S + LATE_SLACK_S, f"pulse lasted {width_s * 1000:.2f} ms"


def _laser(enabled: bool = True) -> tuple[DaqTriggerLaser, SimDigitalOut, SimDigitalIn]:
    trigger, enable = SimDigitalOut(), SimDigitalIn(level=enabled)
    return DaqTriggerLaser(trigger, enable, LaserConfig(pulse_ms=PULSE_S * 1000.0)), trigger, enable


def _finish(laser: DaqTriggerLaser) -> None:
    assert laser.wait_pulse_end(timeout_s=1.0)


def test_one_fire_is_exactly_one_pulse_of_the_configured_length() -> None:
    laser, trigger, _ = _laser()
    laser.fire(12.5)
    assert trigger.level is True
    _finish(laser)
    rise, fall = trigger.edges
    assert (rise.level, fall.level) == (True, False)
    assert rise.t_s == 12.5
    _assert_pulse_length(fall.perf_s - rise.perf_s)
    # The falling edge's engine time is the rise's plus the measured pulse, within the recording delay.
    assert fall.t_s - rise.t_s == pytest.approx(fall.perf_s - rise.perf_s, abs=EARLY_SLACK_S)
    assert laser.pulses_fired == 1


def test_fire_returns_before_the_pulse_ends() -> None:
    laser, trigger, _ = _laser()
    laser.fire(0.0)
    assert laser.pulse_in_progress
    assert len(trigger.edges) == 1
    _finish(laser)
    assert not laser.pulse_in_progress


def test_second_fire_during_a_pulse_is_refused() -> None:
    laser, trigger, _ = _laser()
    laser.fire(0.0)
    with pytest.raises(LaserRefusedError, match="in progress"):
        laser.fire(0.01)
    _finish(laser)
    assert len(trigger.high_intervals_s()) == 1
    assert laser.pulses_fired == 1


def test_concurrent_fires_produce_one_pulse() -> None:
    laser, trigger, _ = _laser()
    refusals: list[LaserRefusedError] = []
    start = threading.Barrier(4)

    def fire() -> None:
        start.wait()
        try:
            laser.fire(0.0)
        except LaserRefusedError as exc:
            refusals.append(exc)

    threads = [threading.Thread(target=fire) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    _finish(laser)
    assert len(refusals) == 3
    assert len(trigger.high_intervals_s()) == 1


def test_a_new_pulse_is_allowed_once_the_previous_one_ended() -> None:
    laser, trigger, _ = _laser()
    for t_s in (0.0, 1.0):
        laser.fire(t_s)
        _finish(laser)
    widths_s = trigger.high_intervals_s()
    assert len(widths_s) == 2
    for width_s in widths_s:
        _assert_pulse_length(width_s)


def test_line_goes_low_after_the_caller_raises() -> None:
    laser, trigger, _ = _laser()

    def fire_then_fail() -> None:
        laser.fire(0.0)
        raise KeyError("engine failure right after firing")

    with pytest.raises(KeyError):
        fire_then_fail()
    _finish(laser)
    assert trigger.level is False
    [width_s] = trigger.high_intervals_s()
    _assert_pulse_length(width_s)


def test_failed_rising_write_drops_the_line_at_once() -> None:
    laser, trigger, _ = _laser()
    trigger.fail_after_writes = 1
    with pytest.raises(SimDaqWriteError):
        laser.fire(0.0)
    _finish(laser)
    assert trigger.level is False
    [width_s] = trigger.high_intervals_s()
    assert width_s < PULSE_S / 2
    assert laser.pulses_fired == 0
    assert not laser.faulted


def test_failed_falling_write_is_retried_until_the_line_is_low() -> None:
    laser, trigger, _ = _laser()
    laser.fire(0.0)
    trigger.fail_after_writes = 2
    _finish(laser)
    assert trigger.level is False
    assert trigger.fail_after_writes == 0
    assert not laser.faulted
    laser.fire(1.0)
    _finish(laser)
    assert len(trigger.high_intervals_s()) == 2


class _BlockedRisingLine(SimDigitalOut):
    """A card whose rising write hangs in the driver and only reaches the line once released."""

    def __init__(self) -> None:
        super().__init__()
        self.entered = threading.Event()
        self.release = threading.Event()

    def set_line(self, value: bool, t_s: float) -> None:
        if value:
            self.entered.set()
            self.release.wait()
        super().set_line(value, t_s)


def test_rising_write_that_lands_after_the_deadline_is_driven_low_again() -> None:
    trigger = _BlockedRisingLine()
    laser = DaqTriggerLaser(trigger, SimDigitalIn(level=True), LaserConfig(pulse_ms=PULSE_S * 1000.0))
    firing = threading.Thread(target=laser.fire, args=(0.0,))
    firing.start()
    try:
        assert trigger.entered.wait(timeout=1.0)
        assert not laser.wait_pulse_end(timeout_s=2 * PULSE_S)
        assert trigger.edges == []
    finally:
        trigger.release.set()
        firing.join()
    _finish(laser)
    assert trigger.level is False
    [width_s] = trigger.high_intervals_s()
    assert width_s < PULSE_S / 2


def test_line_that_never_confirms_low_disables_firing() -> None:
    laser, trigger, _ = _laser()
    laser.fire(0.0)
    trigger.fail_after_writes = 100
    _finish(laser)
    assert laser.faulted
    trigger.fail_after_writes = 0
    with pytest.raises(LaserRefusedError, match="could not be driven low"):
        laser.fire(1.0)
    assert len(trigger.edges) == 2


def test_interlock_reads_the_enable_input() -> None:
    laser, _, enable = _laser(enabled=False)
    assert laser.interlock_ok() is False
    enable.level = True
    assert laser.interlock_ok() is True


def test_open_enable_refuses_to_fire_and_leaves_the_line_untouched() -> None:
    laser, trigger, _ = _laser(enabled=False)
    with pytest.raises(LaserRefusedError, match="hardware enable is open"):
        laser.fire(0.0)
    assert trigger.edges == []
    assert not laser.pulse_in_progress
