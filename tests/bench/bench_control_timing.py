"""Benchmark of the 1 kHz control loop's timing, alone and next to a busy imaging pipeline.

Run from the repository root: python tests/bench/bench_control_timing.py [--seconds 10]

The tick is trivial, so the figures are the loop's own: lateness (tick start minus its deadline) p50 / p99 / max
and missed ticks over the run. The pipeline thread does what the per-frame path does, continuously: a 640 x 640
Gaussian blur (the honeycomb filter), a resize to the 200 px working frame, a 75 px template match, and some pure
Python between them (which holds the GIL, unlike the OpenCV calls). It runs single-threaded in OpenCV, as the engine
does. The scenarios separate what SCHED_FIFO and the short switch interval each contribute.

First it measures what the machine itself takes away from a thread: a pure spin on the clock, counting the gaps in
which it did not run at all (a virtual machine's vCPU preempted by its host, other processes on the cores). No loop
can run a tick inside such a gap, so ticks missed on a machine with long gaps are the machine's, not the loop's.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import threading
import time

import cv2
import numpy as np

from engine.clock import RealClock
from engine.control_timing import DeadlineLoop


class Pipeline:
    """A stand-in for the imaging pipeline: loops until stopped, counting frames."""

    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        self._frame = rng.random((640, 640), dtype=np.float32)
        self._stop = threading.Event()
        self.frames = 0
        self.checksum = 0
        self._thread = threading.Thread(target=self._run, name="pipeline", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            smooth = cv2.GaussianBlur(self._frame, (0, 0), 1.4)
            working = cv2.resize(smooth, (200, 200), interpolation=cv2.INTER_AREA)
            scores = cv2.matchTemplate(working, working[62:137, 62:137], cv2.TM_CCOEFF_NORMED)
            peak = cv2.minMaxLoc(scores)[3]
            bookkeeping = {i: (i * peak[0]) % 7 for i in range(300)}
            self.checksum += sum(bookkeeping.values())
            self.frames += 1

    def __enter__(self) -> Pipeline:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def spin_gaps(seconds: float, gap_s: float) -> tuple[int, float, float]:
    """Gaps longer than gap_s seen by a thread spinning on perf_counter: count, longest (s), total (s)."""
    end_s = time.perf_counter() + seconds
    last_s = time.perf_counter()
    gaps = []
    while last_s < end_s:
        now_s = time.perf_counter()
        if now_s - last_s > gap_s:
            gaps.append(now_s - last_s)
        last_s = now_s
    return len(gaps), max(gaps, default=0.0), sum(gaps)


def measure(
    seconds: float, fifo_priority: int | None, switch_interval_s: float, with_pipeline: bool, spin_s: float
) -> dict:
    state = {"sum": 0.0}

    def tick(k: int, deadline_s: float) -> None:
        state["sum"] += deadline_s

    loop = DeadlineLoop(
        0.001,
        RealClock(),
        tick,
        stats_window_ticks=int(seconds * 1000) + 10,
        spin_s=spin_s,
        fifo_priority=fifo_priority,
        switch_interval_s=switch_interval_s,
    )
    pipeline = Pipeline()
    with pipeline if with_pipeline else contextlib.nullcontext():
        loop.run_in_thread()
        time.sleep(seconds)
        loop.stop()
    figures = loop.stats.snapshot().as_dict()
    figures["scheduler"] = loop.scheduler
    figures["pipeline_fps"] = pipeline.frames / seconds
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each scenario")
    parser.add_argument("--spin-us", type=float, default=300.0, help="spin before each deadline, us")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    count, longest_s, total_s = spin_gaps(args.seconds, 0.001)
    print(
        f"machine: a spinning thread lost {count} gaps > 1 ms in {args.seconds:g} s "
        f"(longest {longest_s * 1e3:.1f} ms, {total_s / args.seconds * 100:.1f} % of the time)"
    )
    default_switch_s = sys.getswitchinterval()
    scenarios = [
        ("alone", 50, 0.0005, False),
        ("with pipeline", 50, 0.0005, True),
        ("with pipeline, normal priority", None, 0.0005, True),
        (f"with pipeline, normal priority, switch {default_switch_s * 1e3:g} ms", None, default_switch_s, True),
    ]
    print(f"1 kHz loop, trivial tick, spin {args.spin_us:g} us, {args.seconds:g} s per scenario")
    print(
        f"{'scenario':<48} {'scheduler':<38} {'p50 us':>7} {'p99 us':>7} {'max us':>8} {'missed':>6} "
        f"{'ticks':>6} {'pipeline fps':>12}"
    )
    for label, priority, switch_s, with_pipeline in scenarios:
        f = measure(args.seconds, priority, switch_s, with_pipeline, args.spin_us * 1e-6)
        print(
            f"{label:<48} {f['scheduler']:<38} {f['lateness_p50_us']:7.1f} {f['lateness_p99_us']:7.1f} "
            f"{f['lateness_max_us']:8.1f} {f['ticks_missed']:6d} {f['ticks_run']:6d} {f['pipeline_fps']:12.1f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
