"""DaqTriggerLaser on the simulated hardware's trigger: each pulse timed by the hardware, measured in its own time.

The simulated hardware (drivers.sim.laser_hardware, in its own process) stamps every edge on its time base, so the
pulse lengths asserted here are the hardware's and hold however loaded the machine is; wall time only bounds the
waits. A feeder thread plays the engine's control tick: it calls keep_alive() every millisecond, which feeds the
hardware watchdog and checks the enable input during a pulse. The kill test runs the laser driver in a console
process of its own (tests/laser_console.py) and kills it with SIGKILL during a pulse; the last test runs the live
engine, whose control ticks feed the watchdog, and stops it.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.laser.daq_trigger import DaqTriggerLaser, LaserRefusedError
from drivers.sim.hardware_layout import LASER_EXPIRED, LASER_EXPIRED_AT_S, LASER_FEED_T, LASER_REFUSED
from drivers.sim.hardware_process import SimHardwareProcess
from drivers.sim.laser_channel import PulseRecord, SimPulseTrigger, pulse_records
from drivers.sim.laser_hardware import TIMEBASE_S, PulseEnd
from endoscan.configuration import load_config
from endoscan.session import build_session
from engine.clock import RealClock
from engine.config import LaserConfig
from engine.instrument_state import InstrumentState
from engine.ports import LaserHealth
from waiting import wait_until

PULSE_MS = 40.0
LONG_PULSE_MS = 500.0
"""Long enough that the enable input, a shut-off or the watchdog, not the counter, ends it."""
WATCHDOG_MS = 100.0
WAIT_S = 10.0
"""Wall-time bound on waiting for the hardware's process to act: generous for a loaded machine."""
CONSOLE = Path(__file__).with_name("laser_console.py")


@pytest.fixture(scope="module")
def hardware() -> Iterator[tuple[SimHardwareProcess, RealClock]]:
    config = load_config()
    clock = RealClock()
    hardware = SimHardwareProcess(config, config.simulation, clock, seed=5)
    yield hardware, clock
    hardware.close()


class Feeder:
    """The control tick's part: keep_alive() every millisecond; the newest health it got back."""

    def __init__(self, laser: DaqTriggerLaser, clock: RealClock) -> None:
        self._laser = laser
        self._clock = clock
        self._running = threading.Event()
        self.health: LaserHealth | None = None
        self._thread = threading.Thread(target=self._feed, name="test-watchdog-feed", daemon=True)

    def start(self) -> None:
        self._running.set()
        self.health = self._laser.keep_alive(self._clock.now_s())
        self._thread.start()

    def _feed(self) -> None:
        while self._running.is_set():
            self.health = self._laser.keep_alive(self._clock.now_s())
            time.sleep(0.001)

    def stop(self) -> None:
        self._running.clear()
        self._thread.join()


class Rig:
    """A laser driver on the shared simulated hardware, its feeder, and the hardware's records from now on."""

    def __init__(self, hardware: SimHardwareProcess, clock: RealClock, pulse_ms: float) -> None:
        self.hardware = hardware
        self.clock = clock
        config = LaserConfig(pulse_ms=pulse_ms, watchdog_ms=WATCHDOG_MS)
        self.laser = DaqTriggerLaser(SimPulseTrigger(hardware.laser, WATCHDOG_MS / 1000.0), config)
        self.laser.rearm()
        self.feeder = Feeder(self.laser, clock)
        self._records_before = len(self.all_records())
        self.refused_before = int(hardware.laser[LASER_REFUSED])

    def all_records(self) -> list[PulseRecord]:
        return pulse_records(self.hardware.laser, self.hardware.pulses)

    def records(self) -> list[PulseRecord]:
        """The pulses the hardware delivered since this rig was made."""
        return self.all_records()[self._records_before :]

    def ended(self) -> list[PulseRecord]:
        assert self.laser.wait_pulse_end(WAIT_S), "the hardware did not end the pulse"
        return self.records()

    def line_high(self) -> bool:
        records = self.records()
        return bool(records) and records[-1].fall_s is None

    def set_enable(self, closed: bool) -> None:
        self.hardware.commands.put(("laser_enable", closed))
        wait_until(lambda: self.laser.interlock_ok() == closed, WAIT_S, f"the enable input {closed=}")


@pytest.fixture
def rig(hardware) -> Iterator[Rig]:
    rig = Rig(*hardware, pulse_ms=PULSE_MS)
    rig.feeder.start()
    yield rig
    rig.feeder.stop()
    rig.set_enable(True)


@pytest.fixture
def long_rig(hardware) -> Iterator[Rig]:
    rig = Rig(*hardware, pulse_ms=LONG_PULSE_MS)
    rig.feeder.start()
    yield rig
    rig.feeder.stop()
    rig.laser.shut_off("test over")
    assert rig.laser.wait_pulse_end(WAIT_S)
    rig.set_enable(True)


def _assert_configured_length(record: PulseRecord, pulse_ms: float = PULSE_MS) -> None:
    assert record.ended_by is PulseEnd.counter
    assert record.length_s == pytest.approx(pulse_ms / 1000.0, abs=TIMEBASE_S), record


def test_one_fire_is_exactly_one_pulse_of_the_configured_length(rig: Rig) -> None:
    rig.laser.fire(rig.clock.now_s())
    [record] = rig.ended()
    _assert_configured_length(record)
    assert record.requested_s == PULSE_MS / 1000.0
    assert rig.laser.pulses_fired == 1


def test_fire_returns_before_the_pulse_ends(rig: Rig) -> None:
    rig.laser.fire(rig.clock.now_s())
    assert rig.laser.pulse_in_progress
    [record] = rig.ended()
    assert not rig.laser.pulse_in_progress
    _assert_configured_length(record)


def test_second_fire_during_a_pulse_is_refused(rig: Rig) -> None:
    rig.laser.fire(rig.clock.now_s())
    with pytest.raises(LaserRefusedError, match="in progress"):
        rig.laser.fire(rig.clock.now_s())
    [record] = rig.ended()
    _assert_configured_length(record)
    assert rig.laser.pulses_fired == 1


def test_concurrent_fires_produce_one_pulse(rig: Rig) -> None:
    refusals: list[LaserRefusedError] = []
    start = threading.Barrier(4)

    def fire() -> None:
        start.wait()
        try:
            rig.laser.fire(rig.clock.now_s())
        except LaserRefusedError as exc:
            refusals.append(exc)

    threads = [threading.Thread(target=fire) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    [record] = rig.ended()
    assert len(refusals) == 3
    _assert_configured_length(record)


def test_a_new_pulse_is_allowed_once_the_previous_one_ended(rig: Rig) -> None:
    for _ in range(2):
        rig.laser.fire(rig.clock.now_s())
        rig.ended()
    first, second = rig.records()
    _assert_configured_length(first)
    _assert_configured_length(second)
    assert first.fall_s is not None and second.rise_s > first.fall_s
    assert int(rig.hardware.laser[LASER_REFUSED]) == rig.refused_before


def test_interlock_reads_the_enable_input(rig: Rig) -> None:
    rig.set_enable(False)
    assert rig.laser.interlock_ok() is False
    rig.set_enable(True)
    assert rig.laser.interlock_ok() is True


def test_open_enable_refuses_to_fire_and_leaves_the_line_untouched(rig: Rig) -> None:
    rig.set_enable(False)
    with pytest.raises(LaserRefusedError, match="hardware enable is open"):
        rig.laser.fire(rig.clock.now_s())
    assert rig.records() == []
    assert not rig.laser.pulse_in_progress


def test_the_enable_opening_during_a_pulse_ends_it_at_once_and_is_reported(long_rig: Rig) -> None:
    rig = long_rig
    rig.laser.fire(rig.clock.now_s())
    wait_until(rig.line_high, WAIT_S, "the trigger high")
    opened_s = rig.clock.now_s()
    rig.set_enable(False)
    [record] = rig.ended()
    assert record.ended_by is PulseEnd.enable_opened
    # Ended when the hardware saw the input open, not at the counter's 500 ms.
    assert record.fall_s is not None and record.fall_s >= opened_s
    assert record.length_s is not None and record.length_s < LONG_PULSE_MS / 1000.0
    health = wait_until(lambda: rig.feeder.health if rig.feeder.health.pulses_cut_short else None, WAIT_S, "report")
    assert health.pulses_cut_short == 1 and health.latched_off is None


def test_shut_off_drops_the_trigger_and_refuses_to_fire_until_rearmed(long_rig: Rig) -> None:
    rig = long_rig
    rig.laser.fire(rig.clock.now_s())
    wait_until(rig.line_high, WAIT_S, "the trigger high")
    rig.laser.shut_off("e-stop")
    [record] = rig.ended()
    assert record.ended_by is PulseEnd.console_stop
    with pytest.raises(LaserRefusedError, match=r"latched off \(e-stop\)"):
        rig.laser.fire(rig.clock.now_s())
    rig.laser.rearm()
    rig.laser.fire(rig.clock.now_s())
    wait_until(rig.line_high, WAIT_S, "the trigger high after the re-arm")
    assert len(rig.records()) == 2


def test_a_watchdog_no_longer_fed_drops_the_trigger_and_latches_the_laser_off(long_rig: Rig) -> None:
    rig = long_rig
    rig.laser.fire(rig.clock.now_s())
    wait_until(rig.line_high, WAIT_S, "the trigger high")
    rig.feeder.stop()  # the console hangs
    last_feed_s = rig.clock.now_s()
    [record] = rig.ended()
    assert record.ended_by is PulseEnd.watchdog
    assert record.fall_s is not None and record.fall_s <= last_feed_s + WATCHDOG_MS / 1000.0 + TIMEBASE_S
    assert record.length_s is not None and record.length_s < LONG_PULSE_MS / 1000.0
    health = rig.laser.keep_alive(rig.clock.now_s())  # feeding again does not clear the latch
    assert health.latched_off == f"the trigger's watchdog expired: no keep-alive for {WATCHDOG_MS:.0f} ms"
    with pytest.raises(LaserRefusedError, match="watchdog expired"):
        rig.laser.fire(rig.clock.now_s())
    rig.laser.rearm()
    assert rig.laser.keep_alive(rig.clock.now_s()).latched_off is None
    rig.feeder = Feeder(rig.laser, rig.clock)
    rig.feeder.start()
    rig.laser.fire(rig.clock.now_s())
    wait_until(rig.line_high, WAIT_S, "the trigger high after the re-arm")


class Console:
    """tests/laser_console.py in a process of its own, driving the shared simulated hardware's laser."""

    def __init__(self, hardware: SimHardwareProcess, clock: RealClock, pulse_ms: float) -> None:
        channel = hardware.laser_channel
        self.process = subprocess.Popen(
            [
                sys.executable,
                str(CONSOLE),
                channel.laser_name,
                channel.pulses_name,
                repr(clock.epoch_perf_s),
                str(pulse_ms),
                str(WATCHDOG_MS),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self._line() == "ready"

    def _line(self) -> str:
        assert self.process.stdout is not None
        return self.process.stdout.readline().strip()

    def fire(self) -> float:
        assert self.process.stdin is not None
        self.process.stdin.write("fire\n")
        self.process.stdin.flush()
        word, t_s = self._line().split()
        assert word == "fired"
        return float(t_s)

    def kill(self) -> float:
        """SIGKILL, as a crashed or killed console; returns the time on the shared clock just before it."""
        killed_s = time.perf_counter()
        os.kill(self.process.pid, signal.SIGKILL)
        self.process.wait()
        return killed_s


@pytest.mark.parametrize("pulse_ms", [PULSE_MS, LONG_PULSE_MS], ids=["40ms_pulse", "500ms_pulse"])
def test_a_console_killed_during_a_pulse_leaves_the_trigger_low_within_the_watchdog_time(hardware, pulse_ms):
    sim, clock = hardware
    before = len(pulse_records(sim.laser, sim.pulses))
    console = Console(sim, clock, pulse_ms)
    try:
        console.fire()
        wait_until(lambda: len(pulse_records(sim.laser, sim.pulses)) > before, WAIT_S, "the pulse started")
        killed_s = console.kill() - clock.epoch_perf_s
    finally:
        if console.process.poll() is None:
            console.process.kill()
    wait_until(lambda: sim.laser[LASER_EXPIRED] == 1.0, WAIT_S, "the watchdog expired")
    [record] = pulse_records(sim.laser, sim.pulses)[before:]
    watchdog_s = WATCHDOG_MS / 1000.0
    assert record.fall_s is not None and record.length_s is not None
    # In the hardware's time: low within the watchdog time of the kill, never longer than the configured pulse.
    assert record.fall_s <= killed_s + watchdog_s + TIMEBASE_S
    assert record.length_s <= pulse_ms / 1000.0 + TIMEBASE_S
    assert float(sim.laser[LASER_EXPIRED_AT_S]) <= killed_s + watchdog_s + TIMEBASE_S
    if pulse_ms > WATCHDOG_MS:
        assert record.ended_by is PulseEnd.watchdog and record.fall_s > killed_s
    # Latched off by the hardware: a new console cannot fire until it re-arms.
    laser = DaqTriggerLaser(
        SimPulseTrigger(sim.laser, watchdog_s), LaserConfig(pulse_ms=PULSE_MS, watchdog_ms=WATCHDOG_MS)
    )
    with pytest.raises(LaserRefusedError, match="watchdog expired"):
        laser.fire(clock.now_s())
    assert len(pulse_records(sim.laser, sim.pulses)) == before + 1


def test_the_live_engine_feeds_the_watchdog_from_its_ticks_and_a_stopped_engine_leaves_the_laser_latched_off():
    session = build_session(load_config(), realtime=True)
    devices = session.devices
    try:
        assert session.sim is not None and session.sim.hardware is not None
        laser_block = session.sim.hardware.laser
        wait_until(lambda: math.isfinite(laser_block[LASER_FEED_T]), WAIT_S, "the engine's first feed")
        first_feed_s = float(laser_block[LASER_FEED_T])
        # Half a second of the hardware's time fed by the engine's control ticks, the watchdog never expiring.
        wait_until(lambda: laser_block[LASER_FEED_T] > first_feed_s + 0.5, WAIT_S, "half a second of feeds")
        assert laser_block[LASER_EXPIRED] == 0.0
        assert session.engine.state.current is not InstrumentState.fault
        session.engine.stop()  # the engine's loops end: nothing feeds the watchdog any more
        last_feed_s = float(laser_block[LASER_FEED_T])
        wait_until(lambda: laser_block[LASER_EXPIRED] == 1.0, WAIT_S, "the watchdog expired")
        watchdog_s = session.engine.config.laser.watchdog_ms / 1000.0
        assert float(laser_block[LASER_EXPIRED_AT_S]) == pytest.approx(last_feed_s + watchdog_s, abs=TIMEBASE_S)
    finally:
        assert devices is not None
        devices.close()
