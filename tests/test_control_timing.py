"""The control loop's timing core: absolute deadlines, missed-tick accounting, statistics, and its thread."""

from __future__ import annotations

import sys
import threading

import pytest

from engine.clock import RealClock, VirtualClock
from engine.control_timing import DeadlineLoop, LoopTimingStats


class Recorder:
    """A tick that records what it was asked to run, and can make itself late by advancing the virtual clock."""

    def __init__(self, clock: VirtualClock | None = None, overruns_s: dict[int, float] | None = None) -> None:
        self.calls: list[tuple[int, float]] = []
        self._clock = clock
        self._overruns_s = overruns_s or {}

    def __call__(self, k: int, deadline_s: float) -> None:
        self.calls.append((k, deadline_s))
        if k in self._overruns_s:
            self._clock.advance(self._overruns_s[k])


def test_exactly_one_tick_per_period_and_no_drift_over_100_s():
    clock = VirtualClock(start_s=5.0)
    ticks = Recorder()
    loop = DeadlineLoop(0.001, clock, ticks)
    assert [loop.step_virtual(5.0 + s) for s in range(1, 101)] == [1000] * 100
    assert [k for k, _ in ticks.calls] == list(range(100_000))
    last_k, last_deadline_s = ticks.calls[-1]
    assert last_deadline_s == pytest.approx(5.0 + 99.999, abs=1e-9)
    assert max(abs(deadline_s - (5.0 + k * 0.001)) for k, deadline_s in ticks.calls) < 1e-9
    assert clock.now_s() == 105.0
    snapshot = loop.stats.snapshot()
    assert snapshot.ticks_run == 100_000 and snapshot.ticks_missed == 0
    assert snapshot.lateness_max_total_us == 0.0 and snapshot.window_ticks == 10_000


def test_an_overrunning_tick_makes_the_late_ticks_skip_never_repeat():
    clock = VirtualClock()
    ticks = Recorder(clock, overruns_s={10: 0.0035})
    loop = DeadlineLoop(0.001, clock, ticks)
    assert loop.step_virtual(1.0) == 998
    run = [k for k, _ in ticks.calls]
    assert 11 not in run and 12 not in run and run[10:12] == [10, 13]
    assert len(run) == len(set(run))
    snapshot = loop.stats.snapshot()
    assert snapshot.ticks_missed == 2
    assert snapshot.lateness_max_us == pytest.approx(500.0)
    assert snapshot.duration_max_us == pytest.approx(3500.0)


def test_a_tick_exactly_one_period_late_still_runs():
    clock = VirtualClock()
    ticks = Recorder(clock, overruns_s={2: 0.5})
    loop = DeadlineLoop(0.25, clock, ticks)
    loop.step_virtual(2.0)
    assert [k for k, _ in ticks.calls] == [0, 1, 2, 3, 4, 5, 6, 7]
    assert loop.stats.snapshot().lateness_max_us == pytest.approx(250_000.0)


def test_missed_ticks_are_counted_across_calls():
    clock = VirtualClock()
    ticks = Recorder(clock, overruns_s={995: 0.0095})
    loop = DeadlineLoop(0.001, clock, ticks)
    assert loop.step_virtual(1.0) == 996
    assert loop.stats.ticks_missed == 4 and clock.now_s() == pytest.approx(1.0045)
    assert loop.step_virtual(2.0) == 996
    run = [k for k, _ in ticks.calls]
    assert run[995:997] == [995, 1004] and len(run) == len(set(run)) == 1992
    assert loop.stats.ticks_missed == 8


def test_stats_keep_a_window_and_totals():
    stats = LoopTimingStats(0.001, window_ticks=10)
    assert stats.snapshot().lateness_p50_us is None
    for i in range(15):
        stats.record(lateness_s=(100 - i) * 1e-6, duration_s=i * 1e-6)
    stats.record_missed(3)
    snapshot = stats.snapshot()
    assert snapshot.window_ticks == 10 and snapshot.ticks_run == 15 and snapshot.ticks_missed == 3
    # The window holds ticks 5..14: lateness 95..86 us, duration 5..14 us.
    assert snapshot.lateness_max_us == pytest.approx(95.0)
    assert snapshot.lateness_p50_us == pytest.approx(90.5)
    assert snapshot.lateness_max_total_us == pytest.approx(100.0)
    assert snapshot.duration_max_us == pytest.approx(14.0)
    assert snapshot.duration_p99_us == pytest.approx(13.91)


def test_the_loop_refuses_the_wrong_clock_and_bad_settings():
    with pytest.raises(TypeError, match="needs a VirtualClock"):
        DeadlineLoop(0.001, RealClock(), Recorder()).step_virtual(1.0)
    with pytest.raises(TypeError, match="needs a real clock"):
        DeadlineLoop(0.001, VirtualClock(), Recorder()).run_in_thread()
    with pytest.raises(ValueError, match="period_s"):
        DeadlineLoop(0.0, VirtualClock(), Recorder())
    with pytest.raises(ValueError, match="spin_s"):
        DeadlineLoop(0.001, VirtualClock(), Recorder(), spin_s=0.002)


def test_thread_runs_ticks_in_order_and_stops_cleanly():
    switch_interval_s = sys.getswitchinterval()
    ticks = Recorder()
    enough = threading.Event()

    def tick(k: int, deadline_s: float) -> None:
        ticks(k, deadline_s)
        if k >= 100:
            enough.set()

    loop = DeadlineLoop(0.001, RealClock(), tick)
    loop.run_in_thread()
    assert sys.getswitchinterval() == pytest.approx(0.0005)
    assert enough.wait(5.0)
    loop.stop()
    assert not loop.running and loop.failure is None
    assert sys.getswitchinterval() == switch_interval_s
    assert loop.scheduler.startswith("SCHED_")
    run = [k for k, _ in ticks.calls]
    assert run == sorted(set(run))
    assert loop.stats.ticks_run + loop.stats.ticks_missed == run[-1] + 1


def test_a_failing_tick_stops_the_thread_and_reports():
    reported: list[BaseException] = []
    failed = threading.Event()

    failing_tick: list[int] = []

    def tick(k: int, deadline_s: float) -> None:
        if k >= 5:  # on a loaded machine tick 5 itself may be missed
            failing_tick.append(k)
            raise RuntimeError("DAQ write failed")

    def on_failure(error: BaseException) -> None:
        reported.append(error)
        failed.set()

    loop = DeadlineLoop(0.001, RealClock(), tick, fifo_priority=None, on_failure=on_failure)
    loop.run_in_thread()
    assert failed.wait(5.0)
    assert isinstance(loop.failure, RuntimeError) and reported == [loop.failure]
    assert loop.scheduler == "SCHED_OTHER (no real-time requested)"
    loop.stop()
    assert failing_tick and loop.stats.ticks_run + loop.stats.ticks_missed == failing_tick[0]
