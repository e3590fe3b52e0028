"""The 1 kHz control loop in a process of its own, for live runs.

In the engine's process the loop shares one interpreter lock with the acquisition thread, the CAN stack's threads and
the console server, and a tick waits for whichever thread holds it: on the 2-core machine lateness p99 ~0.85 ms and
8 % of ticks missed, however high the loop thread's priority. The child process started here holds only what a tick
needs to send a set-point: the set-point arithmetic (engine.setpoint), the current motion program, the servo's
correction ramp and the analog outputs (opened again in the child from the driver's AnalogOutOpener), and runs
engine.control_timing.DeadlineLoop (SCHED_FIFO where granted) on the engine's own monotonic clock. Everything else a
tick does (the encoder readback, the scan's samples, the laser interlock, phase changes, telemetry) stays in the
engine, which drains the child's tick records every millisecond or two and handles each at its own deadline.

Shared with the engine:
  programs   a pipe: (program, servo_on) whenever the motion changes (a new program, a pause or resume), or "hold":
             hold where the tip is commanded now (e-stop, fault, abort; the child knows its last command exactly, the
             engine only as of the last record it drained), or "stop". The child answers once "ready" with the
             scheduler it was granted and, if a tick ever fails, ("failed", reason), after which it sends nothing.
  ramp       [sequence, t0, c0 x, c0 y, t1, c1 x, c1 y] (engine.servo.CorrectionRamp), written by the engine under a
             sequence count that is odd while it writes, so the child never applies a torn ramp.
  records    a ring of [k, deadline, planned x, y, commanded x, y, excess x, y, lateness, duration] per tick with a
             count, and the child's count of missed ticks.
On a VirtualClock, or with analog outputs that cannot be handed over, the engine runs the loop itself (inline or on a
thread) with the same arithmetic.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import time
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from typing import Literal

import numpy as np

from engine.child_process import StopMessage, stop_worker
from engine.clock import RealClock
from engine.config import InstrumentConfig, parse_model
from engine.control_timing import DeadlineLoop, LoopTimingStats
from engine.json_types import JsonDict
from engine.motion import Hold, MotionProgram
from engine.ports import AnalogOut, AnalogOutOpener
from engine.servo import CorrectionRamp
from engine.setpoint import SetpointKernel

log = logging.getLogger(__name__)

RECORD_SLOTS = 4096
"""Tick records kept for the engine: four seconds at 1 kHz, far more than the engine ever lets pile up."""
_RECORD_FIELDS = 10
_K, _T, _PLANNED, _COMMANDED, _EXCESS, _LATENESS, _DURATION = 0, 1, 2, 4, 6, 8, 9
_RAMP_FIELDS = 7
_STARTUP_TIMEOUT_S = 30.0


class ControlProcessError(RuntimeError):
    """The control loop's process could not start, failed, or stopped ticking."""


_ToChild = tuple[Literal["program"], MotionProgram, bool] | tuple[Literal["hold"]] | StopMessage
"""The engine's messages to the child (see "programs" in the module docstring)."""
_ToEngine = tuple[Literal["ready", "failed"], str]
"""The child's messages to the engine: ready with its scheduler, or failed with the error."""


class ControlProcess:
    """Starts, feeds and stops the control loop's process; see the module docstring."""

    def __init__(
        self,
        config: InstrumentConfig,
        opener: AnalogOutOpener,
        clock: RealClock,
        first: MotionProgram,
        ramp: CorrectionRamp,
        *,
        spin_s: float,
        fifo_priority: int | None = 50,
    ) -> None:
        self.period_s = 1.0 / config.rates.daq_hz
        self.stats = LoopTimingStats(self.period_s)
        self._records_memory = shared_memory.SharedMemory(create=True, size=(RECORD_SLOTS + 1) * _RECORD_FIELDS * 8)
        self._records = np.ndarray(
            (RECORD_SLOTS + 1, _RECORD_FIELDS), dtype=np.float64, buffer=self._records_memory.buf
        )
        self._records[...] = 0.0
        self._ramp_memory = shared_memory.SharedMemory(create=True, size=_RAMP_FIELDS * 8)
        self._ramp = np.ndarray((_RAMP_FIELDS,), dtype=np.float64, buffer=self._ramp_memory.buf)
        self._ramp[...] = 0.0
        self.publish_ramp(ramp)
        self._drained = 0
        self._missed_seen = 0
        self.failure: str | None = None
        context = mp.get_context("spawn")
        self._connection: Connection[_ToChild, _ToEngine]
        self._connection, child_end = context.Pipe()
        self._process = context.Process(
            target=_child_main,
            name="endoscan-control",
            daemon=True,
            args=(
                config.instrument_data(),
                opener,
                clock.epoch_perf_s,
                spin_s,
                fifo_priority,
                self._records_memory.name,
                self._ramp_memory.name,
                child_end,
            ),
        )
        self.send_program(first, servo_on=False)
        self._process.start()
        if not self._connection.poll(_STARTUP_TIMEOUT_S):
            self.close()
            raise ControlProcessError("the control loop's process did not start")
        reply = self._connection.recv()
        if reply[0] != "ready":
            self.close()
            raise ControlProcessError(f"the control loop's process did not start: {reply[1]}")
        self.scheduler = f"{reply[1]}, in its own process"

    # --- engine to child -------------------------------------------------------------------------------------------

    def send_program(self, program: MotionProgram, servo_on: bool) -> None:
        """From the next tick on, the tip follows program (plus the servo's correction if servo_on)."""
        self._send(("program", program, servo_on))

    def hold_here(self) -> None:
        """From the next tick on, the tip holds where it is commanded then."""
        self._send(("hold",))

    def _send(self, message: _ToChild) -> None:
        """A loop whose process has ended takes no more messages: that is a failure (the engine faults on it), never
        an exception in the command or fault handling that sent it."""
        try:
            self._connection.send(message)
        except (BrokenPipeError, OSError) as error:
            if self.failure is None:
                self.failure = f"its process ended ({error})"

    def publish_ramp(self, ramp: CorrectionRamp) -> None:
        """The servo's new correction ramp, for the next tick (engine.servo.VisualServo.on_ramp)."""
        shared = self._ramp
        shared[0] += 1.0  # odd: being written
        shared[1:] = (ramp.t0_s, *ramp.c0_um, ramp.t1_s, *ramp.c1_um)
        shared[0] += 1.0

    # --- child to engine -------------------------------------------------------------------------------------------

    def drain(self) -> np.ndarray:
        """The tick records written since the last call, oldest first (rows of the layout in the module docstring);
        their timing goes into stats."""
        written = int(self._records[RECORD_SLOTS, 0])
        missed = int(self._records[RECORD_SLOTS, 1])
        if missed > self._missed_seen:
            self.stats.record_missed(missed - self._missed_seen)
            self._missed_seen = missed
        if written - self._drained > RECORD_SLOTS:
            log.warning(
                "the engine fell %d ticks behind the control loop's records", written - self._drained - RECORD_SLOTS
            )
            self._drained = written - RECORD_SLOTS
        order = np.arange(self._drained, written) % RECORD_SLOTS
        rows = self._records[order].copy()
        self._drained = written
        for row in rows:
            self.stats.record(float(row[_LATENESS]), float(row[_DURATION]))
        self._check_messages()
        return rows

    def _check_messages(self) -> None:
        if self.failure is not None:
            return
        try:
            while self.failure is None and self._connection.poll():
                message = self._connection.recv()
                if message[0] == "failed":
                    self.failure = message[1]
        except (EOFError, OSError):
            self.failure = "its process ended"
        if self.failure is None and not self._process.is_alive():
            self.failure = f"its process ended (exit code {self._process.exitcode})"

    def close(self) -> None:
        stop_worker(self._process, self._connection)
        self._connection.close()
        del self._records, self._ramp
        for memory in (self._records_memory, self._ramp_memory):
            memory.close()
            memory.unlink()


def planned_of(row: np.ndarray) -> np.ndarray:
    return row[_PLANNED : _PLANNED + 2]


def commanded_of(row: np.ndarray) -> np.ndarray:
    return row[_COMMANDED : _COMMANDED + 2]


def excess_of(row: np.ndarray) -> np.ndarray:
    return row[_EXCESS : _EXCESS + 2]


class _ChildLoop:
    """The child's side: one tick = messages, set-point, analog output, record."""

    def __init__(
        self,
        kernel: SetpointKernel,
        analog_out: AnalogOut,
        clock: RealClock,
        connection: Connection[_ToEngine, _ToChild],
        records: np.ndarray,
        ramp: np.ndarray,
    ) -> None:
        self._kernel = kernel
        self._analog_out = analog_out
        self._clock = clock
        self._connection = connection
        self._records = records
        self._shared_ramp = ramp
        self._ramp = CorrectionRamp(0.0, (0.0, 0.0), 0.0, (0.0, 0.0))
        self._ramp_sequence = -1.0
        self._program: MotionProgram = Hold(np.zeros(2))
        self._servo_on = False
        self._last_commanded_um = np.zeros(2)
        self._written = 0
        self.stopping = False
        self.loop: DeadlineLoop | None = None

    def take_messages(self) -> None:
        while self._connection.poll():
            message = self._connection.recv()
            if message[0] == "program":
                self._program, self._servo_on = message[1], message[2]
            elif message[0] == "hold":
                self._program, self._servo_on = Hold(self._last_commanded_um.copy()), False
            elif message[0] == "stop":
                self.stopping = True

    def _correction_at(self, t_s: float) -> np.ndarray:
        shared = self._shared_ramp
        sequence = shared[0]
        if sequence != self._ramp_sequence and sequence % 2.0 == 0.0:
            values = shared[1:].copy()
            if shared[0] == sequence:  # not rewritten meanwhile
                self._ramp = CorrectionRamp(
                    float(values[0]),
                    (float(values[1]), float(values[2])),
                    float(values[3]),
                    (float(values[4]), float(values[5])),
                )
                self._ramp_sequence = sequence
        return np.array(self._ramp.at(t_s))

    def tick(self, k: int, deadline_s: float) -> None:
        start_s = self._clock.now_s()
        self.take_messages()
        planned = self._program.setpoint_um(deadline_s)
        correction = self._correction_at(deadline_s) if self._servo_on else np.zeros(2)
        setpoint = self._kernel.setpoint(planned, correction)
        self._analog_out.write_v(setpoint.v1_v, setpoint.v2_v, deadline_s)
        self._last_commanded_um = setpoint.commanded_um
        records = self._records
        commanded, excess = setpoint.commanded_um, setpoint.excess_um
        records[self._written % RECORD_SLOTS] = (
            k,
            deadline_s,
            planned[0],
            planned[1],
            commanded[0],
            commanded[1],
            excess[0],
            excess[1],
            start_s - deadline_s,
            self._clock.now_s() - start_s,
        )
        self._written += 1
        records[RECORD_SLOTS, 0] = self._written  # after the row: the engine never reads a torn one
        if self.loop is not None:
            records[RECORD_SLOTS, 1] = self.loop.stats.ticks_missed


def _child_main(
    config_data: JsonDict,
    opener: AnalogOutOpener,
    epoch_perf_s: float,
    spin_s: float,
    fifo_priority: int | None,
    records_name: str,
    ramp_name: str,
    connection: Connection[_ToEngine, _ToChild],
) -> None:
    # Stopped by the engine (which first holds the motion) or by its own watchdog when the engine is gone, never by a
    # Ctrl-C or a service stop aimed at the whole process group.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    records_memory = shared_memory.SharedMemory(name=records_name)
    ramp_memory = shared_memory.SharedMemory(name=ramp_name)
    try:
        _run_child(
            config_data,
            opener,
            epoch_perf_s,
            spin_s,
            fifo_priority,
            connection,
            np.ndarray((RECORD_SLOTS + 1, _RECORD_FIELDS), dtype=np.float64, buffer=records_memory.buf),
            np.ndarray((_RAMP_FIELDS,), dtype=np.float64, buffer=ramp_memory.buf),
        )
    except Exception as error:  # start-up failures are reported to the engine, which names them
        log.exception("the control loop's process failed")
        try:
            connection.send(("failed", f"{type(error).__name__}: {error}"))
        except (BrokenPipeError, OSError):
            pass
    finally:
        records_memory.close()
        ramp_memory.close()


def _run_child(
    config_data: JsonDict,
    opener: AnalogOutOpener,
    epoch_perf_s: float,
    spin_s: float,
    fifo_priority: int | None,
    connection: Connection[_ToEngine, _ToChild],
    records: np.ndarray,
    ramp: np.ndarray,
) -> None:
    config = parse_model(InstrumentConfig, config_data, source="control loop")
    kernel = SetpointKernel(config)
    analog_out = opener.open()
    try:
        clock = RealClock(spin_s=spin_s, epoch_perf_s=epoch_perf_s)
        child = _ChildLoop(kernel, analog_out, clock, connection, records, ramp)
        child.take_messages()

        def failed(error: BaseException) -> None:
            connection.send(("failed", f"{type(error).__name__}: {error}"))

        loop = DeadlineLoop(
            1.0 / config.rates.daq_hz,
            clock,
            child.tick,
            spin_s=spin_s,
            fifo_priority=fifo_priority,
            on_failure=failed,
            name="endoscan-control",
        )
        child.loop = loop
        loop.run_in_thread()
        while loop.scheduler == "not started" and loop.running:
            time.sleep(0.001)
        connection.send(("ready", loop.scheduler))
        parent_pid = os.getppid()
        while loop.running and not child.stopping:
            if os.getppid() != parent_pid:  # a killed console must not leave its control loop running
                log.warning("the console's process is gone: the control loop stops")
                break
            time.sleep(0.05)
        loop.stop()
    finally:
        close = getattr(analog_out, "close", None)
        if close is not None:
            close()
