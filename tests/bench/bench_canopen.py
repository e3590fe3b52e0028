"""Benchmark of the CANopen path of the simulated instrument: bring-up, detection of a lost controller, and what
stepping CAN with the simulated world costs a headless (VirtualClock) scan.

Run from the repository root: python tests/bench/bench_canopen.py [--repeats 5] [--no-scan]

  - bring-up: SimCanopenMotors.start() (both controllers: NMT reset and boot-up, identity and PDO maps by SDO, guarding,
    operational, CiA 402 to Switch On Disabled, SOR / LL / APCMOD, first position readback), free-running (wall
    clock, as with real controllers) and stepped (the in-process simulated instrument);
  - a silent controller, free-running: wall time from go_silent() to the master's "no position readback" and
    guarding-lost reports (config: 10 unanswered status periods = 50 ms; 6 unanswered guard requests, 100 ms apart);
  - supervision under load: the free-running pair for --load-s seconds while busy Python threads contend for the
    interpreter (the console's other work on a loaded machine): the longest gap between guard requests and between
    position answers, and whether any healthy controller was declared lost or stale (the aim: none);
  - a silent controller, stepped: the same in instrument time (deterministic);
  - a headless session (darkfield, phi calibration) and the paper's 1.1 mm spiral with the servo, cells phantom, on a
    VirtualClock: wall time in all, and the wall time spent in the CAN stepping (the world's step listener: the
    controllers' ticks, the master's queries, guard requests, waits for the answers and supervision). Without the CAN
    path the run would take about the total minus that share.
"""

from __future__ import annotations

import argparse
import logging
import queue
import statistics
import threading
import time
from collections.abc import Callable

import can
import canopen

from drivers.sim.canopen.sim_bus import SimCanopenMotors
from drivers.sim.instrument import build_sim_instrument
from drivers.sim.mechanics import ServoAxes
from drivers.sim.servo_channel import ServoAxesDrive
from endoscan.configuration import EndoscanConfig, load_config, parse_config
from endoscan.procedures import open_session, run_scan
from engine.clock import VirtualClock
from engine.trajectory import parse_plan

canopen.Network.NOTIFIER_SHUTDOWN_TIMEOUT = 0


def _summary(values_s: list[float]) -> str:
    ms = sorted(v * 1e3 for v in values_s)
    return f"median {statistics.median(ms):.1f} ms, min {ms[0]:.1f}, max {ms[-1]:.1f} (n={len(ms)})"


def _drive(config: EndoscanConfig) -> ServoAxesDrive:
    """Bare simulated axes for the controllers to drive: no world around them."""
    return ServoAxesDrive(ServoAxes(config.actuator, config.simulation.mechanics), config.actuator)


def bring_up(config: EndoscanConfig, repeats: int) -> None:
    free, stepped = [], []
    for _ in range(repeats):
        motors = SimCanopenMotors(_drive(config), config, config.can)
        started = time.perf_counter()
        motors.start()
        free.append(time.perf_counter() - started)
        motors.close()
        stepped_motors = SimCanopenMotors(_drive(config), config, config.can, clock=VirtualClock(), stepped=True)
        started = time.perf_counter()
        stepped_motors.start()
        stepped.append(time.perf_counter() - started)
        stepped_motors.close()
    print(f"bring-up of both controllers, free-running: {_summary(free)}")
    print(f"bring-up of both controllers, stepped:      {_summary(stepped)}")


def silent_free_running(config: EndoscanConfig, repeats: int) -> None:
    stale, lost = [], []
    for _ in range(repeats):
        reports: queue.Queue[tuple[float, str]] = queue.Queue()
        motors = SimCanopenMotors(
            _drive(config),
            config,
            config.can,
            on_fault=lambda cause, reports=reports: reports.put((time.perf_counter(), cause)),
        )
        motors.start()
        motors.power_on()
        silent_at = time.perf_counter()
        motors.controllers[1].go_silent()
        seen: dict[str, float] = {}
        while len(seen) < 2:
            t_s, cause = reports.get(timeout=2.0)
            for key, text in (("stale", "no position readback"), ("lost", "node-guarding requests in a row")):
                if text in cause:
                    seen.setdefault(key, t_s - silent_at)
        stale.append(seen["stale"])
        lost.append(seen["lost"])
        motors.close()
    print(f"silent controller, free-running (wall): stale readback {_summary(stale)}")
    print(f"                                        guarding lost  {_summary(lost)}")


def silent_stepped(config: EndoscanConfig) -> None:
    sim = build_sim_instrument(config, config.simulation, config.can)
    try:
        reports: list[tuple[float, str]] = []
        sim.motors.master.on_fault = lambda cause: reports.append((sim.world.t_s, cause))
        sim.motors.power_on()
        tick = 0

        def step() -> None:
            nonlocal tick
            tick += 1
            sim.analog_out.write_v(0.0, 0.0, tick * 0.001)

        for _ in range(500):
            step()
        silent_at = sim.world.t_s
        started = time.perf_counter()
        sim.motors.controllers[1].go_silent()
        while not any("node-guarding requests in a row" in cause for _, cause in reports):
            step()
        wall_s = time.perf_counter() - started
        first = {
            text: next(t for t, cause in reports if text in cause) - silent_at
            for text in ("no position readback", "node-guarding requests in a row")
        }
        print(
            f"silent controller, stepped (instrument time): stale readback {first['no position readback'] * 1e3:.1f}"
            f" ms, guarding lost {first['node-guarding requests in a row'] * 1e3:.1f} ms ({wall_s:.2f} s of wall time)"
        )
    finally:
        sim.close()


class _FrameTimes(can.Listener):
    """Receive times of the guard requests (remote 0x700 + id) and position answers (0x280 + id) of one node."""

    def __init__(self, node_id: int) -> None:
        self.node_id = node_id
        self.guards: list[float] = []
        self.answers: list[float] = []

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id == 0x700 + self.node_id and msg.is_remote_frame:
            self.guards.append(time.perf_counter())
        elif msg.arbitration_id == 0x280 + self.node_id:
            self.answers.append(time.perf_counter())


def supervision_under_load(config: EndoscanConfig, load_s: float, load_threads: int) -> None:
    faults: list[str] = []
    motors = SimCanopenMotors(_drive(config), config, config.can, on_fault=faults.append)
    motors.start()
    motors.power_on()
    channel = motors.master.bus.channel_info.split()[-1] if motors.master.bus else ""
    times = _FrameTimes(config.can.node_ids[0])
    with can.Bus(interface="virtual", channel=channel) as bus:
        notifier = can.Notifier(bus, [times], timeout=0.05)
        stop = threading.Event()

        def spin() -> None:
            while not stop.is_set():
                sum(k * k for k in range(2000))

        load = [threading.Thread(target=spin, daemon=True) for _ in range(load_threads)]
        for thread in load:
            thread.start()
        time.sleep(load_s)
        stop.set()
        for thread in load:
            thread.join()
        notifier.stop()
    motors.close()
    guard_gaps = [b - a for a, b in zip(times.guards, times.guards[1:])]
    answer_gaps = [b - a for a, b in zip(times.answers, times.answers[1:])]
    print(
        f"supervision, {load_s:.0f} s with {load_threads} busy threads: longest gap between guard requests "
        f"{max(guard_gaps) * 1e3:.0f} ms (nominal {config.can.guard_time_ms} ms, {len(times.guards)} sent), "
        f"between position answers {max(answer_gaps) * 1e3:.0f} ms "
        f"(nominal {1e3 / config.rates.can_status_hz:.0f} ms); faults: {faults or 'none'}"
    )


class _TimedListener:
    """Wraps the world's CAN step listener, adding up the wall time it takes."""

    def __init__(self, inner: Callable[[float], None]) -> None:
        self._inner = inner
        self.total_s = 0.0

    def __call__(self, t_s: float) -> None:
        started = time.perf_counter()
        self._inner(t_s)
        self.total_s += time.perf_counter() - started


def headless_scan(config: EndoscanConfig) -> None:
    plan = parse_plan({"pattern": "spiral", "diameter_um": 1100.0, "speed_um_s": 1000.0, "servo": True})
    session_started = time.perf_counter()
    session = open_session(config)
    world = session.sim.world
    timed = _TimedListener(world.step_listeners[0])
    world.step_listeners[0] = timed
    session_s = time.perf_counter() - session_started
    session_instrument_s = session.clock.now_s()
    try:
        started = time.perf_counter()
        instrument_start_s = session.clock.now_s()
        record, _ = run_scan(session, plan)
        scan_s = time.perf_counter() - started
        scan_instrument_s = session.clock.now_s() - instrument_start_s
    finally:
        session.close()
    print(f"headless session set-up: {session_s:.2f} s wall for {session_instrument_s:.2f} s of instrument time")
    print(
        f"1.1 mm servo spiral ({record.status.value}): {scan_s:.2f} s wall for {scan_instrument_s:.2f} s of "
        f"instrument time; CAN stepping {timed.total_s:.2f} s of it "
        f"({timed.total_s / scan_instrument_s * 1e3:.0f} ms per instrument second, "
        f"{timed.total_s / scan_s * 100:.0f} % of the wall time)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-scan", action="store_true", help="skip the headless scan (about a minute)")
    parser.add_argument("--load-s", type=float, default=20.0, help="duration of the supervision-under-load run")
    parser.add_argument("--load-threads", type=int, default=4)
    args = parser.parse_args()
    logging.basicConfig(level=logging.CRITICAL)
    base = load_config()
    data = base.model_dump(mode="json")
    data["simulation"]["seed"] = 3
    config = parse_config(data, source="bench")
    bring_up(config, args.repeats)
    silent_free_running(config, args.repeats)
    silent_stepped(config)
    supervision_under_load(config, args.load_s, args.load_threads)
    if not args.no_scan:
        headless_scan(config)


if __name__ == "__main__":
    main()
