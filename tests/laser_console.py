"""The smallest console for the laser: a process that holds the laser driver on the simulated hardware's trigger and
feeds its watchdog at the control rate, as the engine's control tick does. Run by the kill test, which kills it
with SIGKILL during a pulse.

    python tests/laser_console.py LASER_BLOCK PULSES_BLOCK EPOCH_PERF_S PULSE_MS WATCHDOG_MS

It prints "ready" once feeding, and on each "fire" line from stdin fires one pulse and prints "fired T" (T on the
shared clock); it never stops feeding by itself.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.laser.daq_trigger import DaqTriggerLaser  # noqa: E402
from drivers.sim.laser_channel import SimLaserChannel  # noqa: E402
from engine.clock import RealClock  # noqa: E402
from engine.config import LaserConfig  # noqa: E402

FEED_PERIOD_S = 0.001


def main(laser_name: str, pulses_name: str, epoch_perf_s: str, pulse_ms: str, watchdog_ms: str) -> None:
    clock = RealClock(epoch_perf_s=float(epoch_perf_s))
    channel = SimLaserChannel(laser_name, pulses_name).open()
    config = LaserConfig(pulse_ms=float(pulse_ms), watchdog_ms=float(watchdog_ms))
    laser = DaqTriggerLaser(channel.trigger(config.watchdog_ms / 1000.0), config)
    laser.rearm()

    def feed() -> None:
        while True:
            laser.keep_alive(clock.now_s())
            time.sleep(FEED_PERIOD_S)

    laser.keep_alive(clock.now_s())
    threading.Thread(target=feed, name="watchdog-feed", daemon=True).start()
    print("ready", flush=True)
    for line in sys.stdin:
        if line.strip() == "fire":
            t_s = clock.now_s()
            laser.fire(t_s)
            print(f"fired {t_s!r}", flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:6])
