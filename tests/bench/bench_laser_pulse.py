"""The laser's hardware-timed pulse and its watchdog on the simulated hardware, measured in the hardware's own time.

Prints, from the simulated hardware's records (drivers.sim.laser_hardware):
  - the length of PULSES pulses fired by a console process (tests/laser_console.py), min and max against the
    configured pulse_ms;
  - a console killed with SIGKILL during a pulse, for the configured pulse and for a pulse longer than the watchdog:
    how long after the kill the trigger went low and the watchdog latched the laser off, against watchdog_ms;
  - the live engine on the simulated instrument (started, nothing commanded) for --live-s: the oldest its newest
    watchdog feed (from its control tick) was when the hardware looked, against watchdog_ms (the margin before a
    loaded machine trips the watchdog).
Run it on an idle machine and under load (stress-ng --cpu 2 --timeout 60s) and compare.

    python tests/bench/bench_laser_pulse.py [--pulses 20] [--live-s 10]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from drivers.sim.hardware_layout import LASER_EXPIRED, LASER_EXPIRED_AT_S, LASER_MAX_FEED_AGE_S
from drivers.sim.hardware_process import SimHardwareProcess
from drivers.sim.laser_channel import PulseRecord, pulse_records
from endoscan.configuration import load_config
from endoscan.session import build_session
from engine.clock import RealClock

CONSOLE = Path(__file__).resolve().parents[1] / "laser_console.py"
LONG_PULSE_MS = 500.0


class Console:
    def __init__(self, hardware: SimHardwareProcess, clock: RealClock, pulse_ms: float, watchdog_ms: float) -> None:
        channel = hardware.laser_channel
        self.process = subprocess.Popen(
            [sys.executable, str(CONSOLE), channel.laser_name, channel.pulses_name, repr(clock.epoch_perf_s)]
            + [str(pulse_ms), str(watchdog_ms)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.process.stdout is not None and self.process.stdout.readline().strip() == "ready"

    def fire(self) -> None:
        assert self.process.stdin is not None and self.process.stdout is not None
        self.process.stdin.write("fire\n")
        self.process.stdin.flush()
        assert self.process.stdout.readline().startswith("fired")

    def kill(self) -> float:
        killed_perf_s = time.perf_counter()
        os.kill(self.process.pid, signal.SIGKILL)
        self.process.wait()
        return killed_perf_s


def _wait(condition: Callable[[], bool], timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError("the simulated hardware did not answer")
        time.sleep(0.002)


def pulse_lengths(
    hardware: SimHardwareProcess, clock: RealClock, pulses: int, pulse_ms: float, watchdog_ms: float
) -> list[float | None]:
    console = Console(hardware, clock, pulse_ms, watchdog_ms)
    before = len(pulse_records(hardware.laser, hardware.pulses))

    def ended(count: int) -> bool:
        records = pulse_records(hardware.laser, hardware.pulses)[before:]
        return len(records) == count and records[-1].fall_s is not None

    try:
        for k in range(pulses):
            console.fire()
            _wait(lambda count=k + 1: ended(count))
    finally:
        console.process.kill()
        console.process.wait()
    return [r.length_s for r in pulse_records(hardware.laser, hardware.pulses)[before:]]


def kill_during_pulse(
    hardware: SimHardwareProcess, clock: RealClock, pulse_ms: float, watchdog_ms: float
) -> tuple[PulseRecord, float, float]:
    console = Console(hardware, clock, pulse_ms, watchdog_ms)
    before = len(pulse_records(hardware.laser, hardware.pulses))
    console.fire()
    _wait(lambda: len(pulse_records(hardware.laser, hardware.pulses)) > before)
    killed_s = console.kill() - clock.epoch_perf_s
    _wait(lambda: hardware.laser[LASER_EXPIRED] == 1.0)
    _wait(lambda: pulse_records(hardware.laser, hardware.pulses)[before].fall_s is not None)
    record = pulse_records(hardware.laser, hardware.pulses)[before]
    return record, killed_s, float(hardware.laser[LASER_EXPIRED_AT_S])


def live_feed_age_s(live_s: float) -> tuple[float, bool, str]:
    session = build_session(load_config(), realtime=True)
    try:
        time.sleep(live_s)
        hardware = session.sim.hardware
        assert hardware is not None
        return (
            float(hardware.laser[LASER_MAX_FEED_AGE_S]),
            bool(hardware.laser[LASER_EXPIRED] == 1.0),
            session.engine.state.current.value,
        )
    finally:
        session.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pulses", type=int, default=20)
    parser.add_argument("--live-s", type=float, default=10.0)
    args = parser.parse_args()
    config = load_config()
    pulse_ms, watchdog_ms = config.laser.pulse_ms, config.laser.watchdog_ms
    clock = RealClock()
    hardware = SimHardwareProcess(config, config.simulation, clock, seed=5)
    try:
        lengths_ms = [1e3 * (s or 0.0) for s in pulse_lengths(hardware, clock, args.pulses, pulse_ms, watchdog_ms)]
        print(
            f"pulses: {len(lengths_ms)} of {pulse_ms:g} ms configured, in the hardware's time: "
            f"min {min(lengths_ms):.4f} ms, max {max(lengths_ms):.4f} ms"
        )
        for kill_pulse_ms in (pulse_ms, LONG_PULSE_MS):
            record, killed_s, expired_at_s = kill_during_pulse(hardware, clock, kill_pulse_ms, watchdog_ms)
            assert record.fall_s is not None and record.length_s is not None
            print(
                f"console killed {1e3 * (killed_s - record.rise_s):.1f} ms into a {kill_pulse_ms:g} ms pulse: "
                f"trigger low {1e3 * (record.fall_s - killed_s):.1f} ms after the kill ({record.ended_by.name}), "
                f"pulse {1e3 * record.length_s:.4f} ms; watchdog latched {1e3 * (expired_at_s - killed_s):.1f} ms "
                f"after the kill (watchdog {watchdog_ms:g} ms)"
            )
    finally:
        hardware.close()
    age_s, expired, state = live_feed_age_s(args.live_s)
    print(
        f"live engine, idle {args.live_s:g} s: oldest watchdog feed {1e3 * age_s:.1f} ms "
        f"(watchdog {watchdog_ms:g} ms), watchdog {'EXPIRED' if expired else 'never expired'}, state {state}"
    )


if __name__ == "__main__":
    main()
