"""Where and how the engine's loops run, chosen once when the engine is built (runner_for).

InlineRunner (VirtualClock): nothing runs by itself. advance_to() runs every control tick due, in time order, on the
caller's thread, and polls the camera right after each tick, so a whole session is deterministic and as fast as the
CPU allows. The mosaicker runs in-process.

LiveRunner (a real clock): start() starts the acquisition thread and the 1 kHz loop. The set-point part of each tick
runs in a process of its own (engine.control_process) when the analog outputs can be handed over to it and the clock
can be shared with another process (RealClock): there no thread of the engine's process can hold up a tick, and a
supervisor thread here does the rest of each tick's work from the records it drains every millisecond or two, and
faults the engine when the loop's process fails or stalls. Otherwise the loop runs on a thread of this process. The
mosaicker runs in a worker process (engine.vision_process), off this process's interpreter lock.

Either way the tick's work is the same code (engine.control_tick) and so is the frame's (engine.acquisition).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from engine.acquisition import Acquisition
from engine.clock import Clock, RealClock, VirtualClock
from engine.config import InstrumentConfig
from engine.control_process import ControlProcess, commanded_of, excess_of, planned_of
from engine.control_tick import ControlTick
from engine.control_timing import DeadlineLoop, LoopTimingStats
from engine.engine_devices import EngineDevices
from engine.engine_settings import EngineSettings
from engine.events import EventCode, EventLog
from engine.imaging import ImagingPipeline
from engine.json_types import JsonValue
from engine.mosaicker import Mosaicker, MosaickerConfig
from engine.motion_control import MotionControl
from engine.ports import HandoverAnalogOut
from engine.servo import VisualServo
from engine.vision_process import ProcessMosaicker

log = logging.getLogger(__name__)

_JOIN_TIMEOUT_S = 2.0
_IDLE_POLL_S = 0.0005
"""The acquisition thread's pause when the camera has no new frame."""
_SUPERVISE_EVERY_S = 0.001


class Runner:
    """What both runners do: run the control tick at its deadlines and make the mosaicker that fits where frames are
    processed. The engine holds one and never asks which."""

    def __init__(self, loop: DeadlineLoop) -> None:
        self.loop = loop

    def start(self) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        raise NotImplementedError

    def advance_to(self, t_s: float) -> None:
        raise NotImplementedError

    @property
    def loop_stats(self) -> LoopTimingStats:
        """The 1 kHz loop's timing, wherever it runs."""
        return self.loop.stats

    @property
    def loop_scheduler(self) -> str:
        """How the 1 kHz loop is scheduled, and where."""
        return self.loop.scheduler

    def new_mosaicker(
        self, pipeline: ImagingPipeline, background: np.ndarray, um_per_camera_px: float, config: MosaickerConfig
    ) -> Mosaicker | ProcessMosaicker:
        raise NotImplementedError

    def close_mosaicker(self, mosaicker: Mosaicker | ProcessMosaicker | None) -> None:
        """Release what a mosaicker made by new_mosaicker holds (nothing, in-process)."""


class InlineRunner(Runner):
    """VirtualClock: see the module docstring."""

    def __init__(
        self,
        period_s: float,
        clock: VirtualClock,
        settings: EngineSettings,
        tick: ControlTick,
        acquisition: Acquisition,
        fault: Callable[[str], None],
    ) -> None:
        super().__init__(_deadline_loop(period_s, clock, settings, self._tick, fault))
        self._control_tick = tick
        self._acquisition = acquisition

    def _tick(self, tick: int, t_s: float) -> None:
        """The acquisition shares the tick: the camera is polled right after each control tick."""
        self._control_tick.tick(tick, t_s)
        self._acquisition.poll_camera()

    def start(self) -> None:
        raise RuntimeError("a VirtualClock engine is stepped with advance_to(), not started")

    def stop(self) -> None:
        self.loop.stop()

    def advance_to(self, t_s: float) -> None:
        """Run every control tick and camera frame due up to t_s, in time order."""
        self.loop.step_virtual(t_s)

    def new_mosaicker(
        self, pipeline: ImagingPipeline, background: np.ndarray, um_per_camera_px: float, config: MosaickerConfig
    ) -> Mosaicker:
        return Mosaicker(pipeline, um_per_camera_px, config)


class LiveRunner(Runner):
    """A real clock: see the module docstring. process_clock: the clock the control loop's process can share (None:
    the loop stays on a thread of this process)."""

    def __init__(
        self,
        config: InstrumentConfig,
        period_s: float,
        clock: Clock,
        process_clock: RealClock | None,
        settings: EngineSettings,
        devices: EngineDevices,
        motion: MotionControl,
        servo: VisualServo,
        tick: ControlTick,
        acquisition: Acquisition,
        fault: Callable[[str], None],
        events: EventLog,
    ) -> None:
        super().__init__(_deadline_loop(period_s, clock, settings, tick.tick, fault))
        self._events = events
        self._config = config
        self._clock = clock
        self._process_clock = process_clock
        self._devices = devices
        self._motion = motion
        self._servo = servo
        self._control_tick = tick
        self._acquisition = acquisition
        self._fault = fault
        self._settings = settings
        self._running = threading.Event()
        self._acquisition_thread: threading.Thread | None = None
        self._supervisor_thread: threading.Thread | None = None
        self.control_process: ControlProcess | None = None

    def start(self) -> None:
        """The control loop (in its process with a supervisor thread, or on a thread) and the acquisition thread."""
        self._running.set()
        analog_out = self._devices.analog_out
        process_clock = self._process_clock
        if self._settings.control_process and isinstance(analog_out, HandoverAnalogOut) and process_clock is not None:
            motion = self._motion
            with motion.lock:
                self.control_process = ControlProcess(
                    self._config,
                    analog_out.hand_over(),
                    process_clock,
                    motion.program,
                    self._servo.ramp,
                    spin_s=self._settings.control_process_spin_s,
                )
                motion.control_process = self.control_process
                self._servo.on_ramp = self.control_process.publish_ramp
            self._supervisor_thread = threading.Thread(
                target=self._supervise_control_process, name="endoscan-supervisor", daemon=True
            )
            self._supervisor_thread.start()
        else:
            self.loop.run_in_thread()
        self._acquisition_thread = threading.Thread(
            target=self._acquisition_loop, name="endoscan-acquisition", daemon=True
        )
        self._acquisition_thread.start()

    def stop(self) -> None:
        self._running.clear()
        if self._supervisor_thread is not None:
            self._supervisor_thread.join(timeout=_JOIN_TIMEOUT_S)
            self._supervisor_thread = None
        if self.control_process is not None:
            self._servo.on_ramp = None
            self.control_process.close()
        self.loop.stop()
        if self._acquisition_thread is not None:
            self._acquisition_thread.join(timeout=_JOIN_TIMEOUT_S)
            self._acquisition_thread = None

    def advance_to(self, t_s: float) -> None:
        raise RuntimeError("advance_to() needs a VirtualClock engine")

    @property
    def loop_stats(self) -> LoopTimingStats:
        return self.loop.stats if self.control_process is None else self.control_process.stats

    @property
    def loop_scheduler(self) -> str:
        return self.loop.scheduler if self.control_process is None else self.control_process.scheduler

    def new_mosaicker(
        self, pipeline: ImagingPipeline, background: np.ndarray, um_per_camera_px: float, config: MosaickerConfig
    ) -> ProcessMosaicker:
        return ProcessMosaicker(pipeline, background, um_per_camera_px, config)

    def close_mosaicker(self, mosaicker: Mosaicker | ProcessMosaicker | None) -> None:
        if isinstance(mosaicker, ProcessMosaicker):
            mosaicker.close()

    def _acquisition_loop(self) -> None:
        while self._running.is_set():
            if not self._acquisition.poll_camera():
                time.sleep(_IDLE_POLL_S)

    def _supervise_control_process(self) -> None:
        """Each tick's record handled at its deadline. A loop that fails, or stalls past control_stall_fault_s, is a
        fault; one that is merely late (past control_stall_s: a busy computer, since the drives hold the last
        set-point and the laser's hardware watchdog holds it off meanwhile) is a warning, once per episode."""
        process = self.control_process
        if process is None:
            return
        last_record_s = self._clock.now_s()
        faulted = False
        late = False
        while self._running.is_set():
            rows = process.drain()
            now_s = self._clock.now_s()
            if len(rows):
                if late:
                    late = False
                    self._late(
                        EventCode.control_on_time,
                        f"The control loop keeps time again (no tick for {now_s - last_record_s:.2f} s).",
                    )
                last_record_s = now_s
            for row in rows:
                with self._motion.lock:
                    motion = self._motion.program  # per tick, as the inline tick reads it: a tick may change it
                self._control_tick.after_setpoint(
                    int(row[0]), float(row[1]), motion, planned_of(row), commanded_of(row), excess_of(row)
                )
            stalled_s = now_s - last_record_s
            if not faulted and process.failure is not None:
                faulted = True
                self._fault(f"control loop: {process.failure}")
            elif not faulted and stalled_s > self._settings.control_stall_fault_s:
                faulted = True
                self._fault(f"control loop: no tick for {1e3 * stalled_s:.0f} ms")
            elif not faulted and not late and stalled_s > self._settings.control_stall_s:
                late = True
                self._late(
                    EventCode.control_late,
                    f"The control loop is late: no tick for {1e3 * stalled_s:.0f} ms (the computer is busy). The "
                    "drives hold the last position meanwhile; the instrument stops if this lasts "
                    f"{self._settings.control_stall_fault_s:g} s.",
                    stalled_ms=round(1e3 * stalled_s),
                )
            time.sleep(_SUPERVISE_EVERY_S)

    def _late(self, code: EventCode, message: str, **details: JsonValue) -> None:
        """A warning, not a fault: the loop is late, not gone (one event per episode)."""
        log.warning("%s", message)
        self._events.append(code, message, **details)


def runner_for(
    config: InstrumentConfig,
    clock: Clock,
    settings: EngineSettings,
    devices: EngineDevices,
    motion: MotionControl,
    servo: VisualServo,
    tick: ControlTick,
    acquisition: Acquisition,
    fault: Callable[[str], None],
    events: EventLog,
) -> Runner:
    """The runner for this clock: inline on a VirtualClock, live otherwise (with the control loop's process possible
    only on a RealClock, whose time another process can keep)."""
    period_s = 1.0 / config.rates.daq_hz
    if isinstance(clock, VirtualClock):
        return InlineRunner(period_s, clock, settings, tick, acquisition, fault)
    process_clock = clock if isinstance(clock, RealClock) else None
    return LiveRunner(
        config, period_s, clock, process_clock, settings, devices, motion, servo, tick, acquisition, fault, events
    )


def _deadline_loop(
    period_s: float,
    clock: Clock,
    settings: EngineSettings,
    tick: Callable[[int, float], None],
    fault: Callable[[str], None],
) -> DeadlineLoop:
    return DeadlineLoop(
        period_s,
        clock,
        tick,
        spin_s=settings.spin_s,
        switch_interval_s=settings.switch_interval_s,
        on_failure=lambda error: fault(f"control loop: {error}"),
    )
