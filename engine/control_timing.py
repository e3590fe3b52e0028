"""The 1 kHz control loop's timing core, independent of what the loop controls.

Ticks run at absolute deadlines t0 + k * period, never at "previous tick + period", so lateness does not accumulate
into drift: over any long run the loop makes exactly one tick per period on average. A tick that would start more
than one period after its deadline is skipped and counted as missed (the loop catches up on the next deadline
instead of running a burst of stale ticks), and no tick index ever runs twice. Each tick receives its index k and its
deadline, so what it computes (a setpoint for time t) is tied to the deadline, not to when the thread got to run.

Two ways to run it:
* run_in_thread(): a dedicated thread with the best timing CPython offers next to a busy imaging pipeline. It
  sleeps coarsely until spin_s before the deadline (a sleeping thread wakes about 0.1 ms late, more in the tail) and
  spins on the clock for the rest; while it runs, the interpreter's switch interval is shortened (5 ms by default:
  a thread holding the GIL in pure Python may keep the loop waiting that long) and the thread asks for SCHED_FIFO,
  which the instrument computer grants to the root service (elsewhere the loop logs that it runs at normal
  priority). Nothing is pinned to a core unless asked. tests/bench/bench_control_timing.py measures it; on the
  2-core development VM, whose host itself takes a spinning thread away for over 1 ms some 4 to 85 times a second,
  SCHED_FIFO is what matters: next to the pipeline, lateness p50 1-2 us and p99 3-80 us, and 0.5-0.9 % of ticks
  missed, about as many as the host's own gaps; at normal priority p99 0.2-1 ms and 1.5-19 % missed, depending on
  what else the cores run. The shorter switch interval made no difference there that stood out of that spread.
  The live engine runs this thread in a process of its own (engine.control_process), where no other thread of the
  console competes for its interpreter lock.
* step_virtual(until_s) on a VirtualClock: runs every tick due before until_s synchronously, deterministically and
  faster than real time, for tests and headless scans.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from engine.clock import Clock, VirtualClock
from engine.json_types import JsonDict

logger = logging.getLogger(__name__)

Tick = Callable[[int, float], None]
"""tick(k, deadline_s): the work of tick k, whose deadline is t0 + k * period (clock seconds)."""

# Deadlines within this fraction of a period of until_s count as at until_s (floating-point slack of k * period).
_DEADLINE_SLACK_PERIODS = 1e-9


@dataclass(frozen=True, slots=True)
class LoopTimingSnapshot:
    """The loop's timing figures at one time, in us. Counters cover every tick; the percentiles (None before the
    first tick) cover the last window_ticks; lateness_max_total_us is the worst lateness of all ticks run."""

    period_us: float
    ticks_run: int
    ticks_missed: int
    window_ticks: int
    lateness_p50_us: float | None
    lateness_p99_us: float | None
    lateness_max_us: float | None
    lateness_max_total_us: float | None
    duration_p50_us: float | None
    duration_p99_us: float | None
    duration_max_us: float | None

    def as_dict(self) -> JsonDict:
        """The JSON document (its keys are the field names), as the console and the scan summaries hold it."""
        return asdict(self)


class LoopTimingStats:
    """Lateness (start minus deadline) and duration of the last window_ticks ticks, plus totals since the start.

    Written by the loop, read by anyone (snapshot() takes a consistent copy under a lock held for microseconds).
    """

    def __init__(self, period_s: float, window_ticks: int = 10_000) -> None:
        if window_ticks < 1:
            raise ValueError(f"window_ticks must be at least 1, got {window_ticks}")
        self.period_s = period_s
        self._lateness_s = np.zeros(window_ticks)
        self._duration_s = np.zeros(window_ticks)
        self._lock = threading.Lock()
        self._ticks_run = 0
        self._ticks_missed = 0
        self._max_lateness_s = 0.0

    def record(self, lateness_s: float, duration_s: float) -> None:
        with self._lock:
            slot = self._ticks_run % len(self._lateness_s)
            self._lateness_s[slot] = lateness_s
            self._duration_s[slot] = duration_s
            self._ticks_run += 1
            self._max_lateness_s = max(self._max_lateness_s, lateness_s)

    def record_missed(self, ticks: int) -> None:
        with self._lock:
            self._ticks_missed += ticks

    @property
    def ticks_run(self) -> int:
        return self._ticks_run

    @property
    def ticks_missed(self) -> int:
        return self._ticks_missed

    def snapshot(self) -> LoopTimingSnapshot:
        """Figures for the UI and benchmarks, in us; percentiles are None before the first tick."""
        with self._lock:
            n = min(self._ticks_run, len(self._lateness_s))
            lateness_s = self._lateness_s[:n].copy()
            duration_s = self._duration_s[:n].copy()
            ticks_run, ticks_missed, max_total_s = self._ticks_run, self._ticks_missed, self._max_lateness_s

        def us(values: np.ndarray, q: float) -> float | None:
            return float(np.percentile(values, q)) * 1e6 if len(values) else None

        return LoopTimingSnapshot(
            period_us=self.period_s * 1e6,
            ticks_run=ticks_run,
            ticks_missed=ticks_missed,
            window_ticks=n,
            lateness_p50_us=us(lateness_s, 50),
            lateness_p99_us=us(lateness_s, 99),
            lateness_max_us=us(lateness_s, 100),
            lateness_max_total_us=max_total_s * 1e6 if ticks_run else None,
            duration_p50_us=us(duration_s, 50),
            duration_p99_us=us(duration_s, 99),
            duration_max_us=us(duration_s, 100),
        )


class DeadlineLoop:
    """Run tick(k, deadline_s) at deadlines t0_s + k * period_s.

    t0_s defaults to the clock's time when the loop first runs (plus one period in a thread, so the first tick is not
    born late). A tick that raises stops the loop: the exception is logged, kept in `failure` and handed to
    on_failure (from the loop's thread), so the engine can stop the instrument.
    """

    def __init__(
        self,
        period_s: float,
        clock: Clock,
        tick: Tick,
        *,
        t0_s: float | None = None,
        stats_window_ticks: int = 10_000,
        spin_s: float = 0.0003,
        switch_interval_s: float = 0.0005,
        fifo_priority: int | None = 50,
        cpu: int | None = None,
        on_failure: Callable[[BaseException], None] | None = None,
        name: str = "control-loop",
    ) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be a positive number of seconds, got {period_s!r}")
        if not (0 <= spin_s < period_s):
            raise ValueError(f"spin_s must be within [0, period_s), got {spin_s!r}")
        self.period_s = float(period_s)
        self.stats = LoopTimingStats(period_s, stats_window_ticks)
        self._clock = clock
        self._tick = tick
        self._t0_s = t0_s
        self._next_k = 0
        self._spin_s = spin_s
        self._switch_interval_s = switch_interval_s
        self._fifo_priority = fifo_priority
        self._cpu = cpu
        self._on_failure = on_failure
        self._name = name
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._saved_switch_interval_s: float | None = None
        self.failure: BaseException | None = None
        self.scheduler = "not started"

    def deadline_s(self, k: int) -> float:
        """Deadline of tick k: computed from t0, never accumulated, so it cannot drift. t0 is fixed when the loop
        first runs."""
        if self._t0_s is None:
            raise RuntimeError("the loop has not run yet: its deadlines are not fixed")
        return self._t0_s + k * self.period_s

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # --- one tick, shared by both ways of running ------------------------------------------------------------------

    def _run_one(self, k: int, start_s: float, k_end: int | None = None) -> int:
        """Run tick k (or, if it starts over a period late, the first later tick that does not); returns the next k.

        With k_end, ticks from k_end on are left to the next call, even if that means skipping without running.
        """
        late_periods = (start_s - self.deadline_s(k)) / self.period_s
        if late_periods > 1.0:
            k_run = k + math.ceil(late_periods - 1.0)
            while start_s - self.deadline_s(k_run) > self.period_s:
                k_run += 1
            if k_end is not None and k_run >= k_end:
                self.stats.record_missed(k_end - k)
                return k_end
            self.stats.record_missed(k_run - k)
            k = k_run
        deadline_s = self.deadline_s(k)
        self._tick(k, deadline_s)
        self.stats.record(start_s - deadline_s, self._clock.now_s() - start_s)
        return k + 1

    # --- virtual time ----------------------------------------------------------------------------------------------

    def step_virtual(self, until_s: float) -> int:
        """Run, synchronously, every tick whose deadline is before until_s; returns how many ran.

        A deadline at until_s belongs to the next call, so successive calls at whole seconds run exactly one second
        of ticks each. A tick may advance the VirtualClock itself (an overrun); the ticks it makes late by more
        than a period are skipped and counted as missed. The clock is left at until_s or later.
        """
        if not isinstance(self._clock, VirtualClock):
            raise TypeError("step_virtual needs a VirtualClock; a real clock runs with run_in_thread()")
        if self.running:
            raise RuntimeError("the loop is running in its thread")
        if self._t0_s is None:
            self._t0_s = self._clock.now_s()
        k_end = math.ceil((until_s - self._t0_s) / self.period_s - _DEADLINE_SLACK_PERIODS)
        ran_before = self.stats.ticks_run
        k = self._next_k
        while k < k_end:
            self._clock.advance_to(self.deadline_s(k))
            k = self._run_one(k, self._clock.now_s(), k_end)
        self._next_k = k
        self._clock.advance_to(until_s)
        return self.stats.ticks_run - ran_before

    # --- real time -------------------------------------------------------------------------------------------------

    def run_in_thread(self) -> None:
        """Start the loop in its own thread (see the module docstring for how it keeps time)."""
        if isinstance(self._clock, VirtualClock):
            raise TypeError("run_in_thread needs a real clock; a VirtualClock runs with step_virtual()")
        if self.running:
            raise RuntimeError("the loop is already running")
        if self._t0_s is None:
            self._t0_s = self._clock.now_s() + self.period_s
        self._stop.clear()
        self.failure = None
        self._saved_switch_interval_s = sys.getswitchinterval()
        sys.setswitchinterval(self._switch_interval_s)
        self._thread = threading.Thread(target=self._thread_main, name=self._name, daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop after the tick in progress, join the thread and restore the switch interval."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RuntimeError(f"{self._name} did not stop within {timeout_s} s (a tick that does not return?)")
            self._thread = None
        if self._saved_switch_interval_s is not None:
            sys.setswitchinterval(self._saved_switch_interval_s)
            self._saved_switch_interval_s = None

    def _thread_main(self) -> None:
        self.scheduler = self._enter_realtime()
        k = self._next_k
        try:
            while self._wait_until(self.deadline_s(k)):
                k = self._run_one(k, self._clock.now_s())
        except BaseException as error:  # noqa: BLE001 - any failure must stop the loop visibly, not kill it silently
            self.failure = error
            logger.exception("%s stopped: tick %d failed", self._name, k)
            if self._on_failure is not None:
                self._on_failure(error)
        finally:
            self._next_k = k

    def _wait_until(self, deadline_s: float) -> bool:
        """Sleep, then spin, until deadline_s; False if the loop was stopped meanwhile."""
        clock = self._clock
        coarse_s = deadline_s - clock.now_s() - self._spin_s
        if coarse_s > 0 and self._stop.wait(coarse_s):
            return False
        # Spin the last fraction, yielding the interpreter lock on every turn so the pipeline's threads keep running.
        while clock.now_s() < deadline_s:
            time.sleep(0)
        return not self._stop.is_set()

    def _enter_realtime(self) -> str:
        """Ask for SCHED_FIFO and the requested core for this thread; describe what was granted."""
        if self._cpu is not None:
            os.sched_setaffinity(0, {self._cpu})
        if self._fifo_priority is None:
            return "SCHED_OTHER (no real-time requested)"
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._fifo_priority))
        except (AttributeError, OSError) as error:
            logger.info("%s: SCHED_FIFO not granted (%s); running at normal priority", self._name, error)
            return "SCHED_OTHER (SCHED_FIFO not granted)"
        logger.info("%s: running SCHED_FIFO priority %d", self._name, self._fifo_priority)
        return f"SCHED_FIFO {self._fifo_priority}"
