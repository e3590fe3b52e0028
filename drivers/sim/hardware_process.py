"""The simulated instrument as separate hardware: its own process, its own real-time loop.

Live, the simulator must behave like the real instrument, whose camera, DAQ and motor controllers do their work
outside the console's process. Run in the console's own process, the simulator's rendering (a few ms of Python and
OpenCV per frame) competes with the control loop and the pipeline for the interpreter lock, and frames come late or
not at all. Here the physics (1 kHz) and the camera (at the probe's rate) run in a child process on the same
monotonic clock as the engine's RealClock; the devices the engine holds are thin proxies over shared memory:
the latest analog set-values in, encoder angles and frames out, in the same order the hardware would give them.

Shared state (all float64 unless named): a ring of set-values [t, v1, v2] with a write count (the DAQ's output
buffer: the child applies every sample at its own time, as hardware-timed analog output does, however late the
child's loop runs after a long frame render); state [t, angle1, angle2, lifted, alive];
a ring of the probe's true tissue position [t, x, y] (the ground truth, for tools and tests only); a ring of frames
(uint8/uint16 pixels) with [write index, t_acq, camera seq] per slot (the camera's own frame counter, so the
engine sees the frames the camera dropped); laser shots [t, drive x, y, tissue x, y]; the laser trigger's block and
its pulse records (drivers.sim.laser_hardware: the console asks for a pulse there, the hardware times it and feeds
its watchdog from there). Commands that are events rather than levels (lift or lower the probe, stop, the motor
controllers' power stages, the laser's enable input) go through a queue.
The motor controllers themselves stay in the engine's process, on its CAN bus (drivers.sim.process_channel).

This module is the parent's side: the handle that starts and stops the child and the proxies the engine holds. What
runs in the child is drivers.sim.hardware_main; the blocks' layout, shared by both, is drivers.sim.hardware_layout.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np

from drivers.laser.daq_trigger import DaqTriggerLaser
from drivers.sim.config import SimulationConfig
from drivers.sim.hardware_layout import (
    FRAME_SLOTS,
    LASER_FEED_T,
    LASER_FIELDS,
    LASER_PULSE_COUNT,
    MAX_PULSES,
    MAX_SHOTS,
    PULSE_FIELDS,
    SETPOINT_SLOTS,
    STATE_A1,
    STATE_A2,
    STATE_ALIVE,
    STATE_FIELDS,
    STATE_LIFTED,
    TRUTH_SLOTS,
    HardwareCommand,
    Layout,
    shared_block,
)
from drivers.sim.hardware_main import run_hardware
from drivers.sim.laser_channel import PulseRecord, SimLaserChannel, SimPulseTrigger, pulse_records
from drivers.sim.world import LaserShot
from engine.clock import RealClock
from engine.config import InstrumentConfig, LaserConfig
from engine.ports import Frame

log = logging.getLogger(__name__)

START_TIMEOUT_S = 90.0
"""The longest the simulated instrument's process may take to become ready: generous, because on a loaded 2-core
machine its start-up (an interpreter, numpy, OpenCV, the phantom's tissue) took many times its idle second or two
and the earlier fixed 30 s wait failed; only a child that never becomes ready reaches it. Below the test server's
own 120 s start-up limit (tests/server_harness.py), so that its retry sees this message."""
_PROGRESS_EVERY_S = 5.0
"""While the child starts, a line this often says it still is."""
_READY_POLL_S = 0.01

_OPERATOR_WAIT_S = 2.0
"""How long the operator's actions (lift, lower, the enable key) wait for the hardware to show them."""


class SimHardwareProcess:
    """Starts, feeds and stops the child process; the proxies below read and write its shared state."""

    def __init__(
        self, config: InstrumentConfig, simulation: SimulationConfig, clock: RealClock, seed: int | None = None
    ) -> None:
        probe = config.active_probe
        dtype = "uint8" if simulation.bit_depth == 8 else "uint16"
        shape = (probe.camera_px, probe.camera_px)
        self._blocks: list[shared_memory.SharedMemory] = []
        frames_mem, self.frames = self._create(None, (FRAME_SLOTS, *shape), dtype)
        meta_mem, self.frame_meta = self._create(None, (FRAME_SLOTS + 1, 3), "float64")
        state_mem, self.state = self._create(None, (STATE_FIELDS,), "float64")
        setpoint_mem, self.setpoint = self._create(None, (SETPOINT_SLOTS + 1, 3), "float64")
        truth_mem, self.truth = self._create(None, (TRUTH_SLOTS + 1, 3), "float64")
        shots_mem, self.shots = self._create(None, (MAX_SHOTS + 1, 5), "float64")
        laser_mem, self.laser = self._create(None, (LASER_FIELDS,), "float64")
        pulses_mem, self.pulses = self._create(None, (MAX_PULSES, PULSE_FIELDS), "float64")
        self.frame_meta[:FRAME_SLOTS, 0] = -1
        self.laser[LASER_FEED_T] = math.nan  # never fed: the watchdog runs from the console's first feed
        layout = Layout(
            shape,
            dtype,
            frames_mem.name,
            meta_mem.name,
            state_mem.name,
            setpoint_mem.name,
            truth_mem.name,
            shots_mem.name,
            laser_mem.name,
            pulses_mem.name,
        )
        self.layout = layout
        self.laser_channel = SimLaserChannel(laser_mem.name, pulses_mem.name)
        context = mp.get_context("spawn")
        self.commands: mp.Queue[HardwareCommand] = context.Queue()
        self._process = context.Process(
            target=run_hardware,
            name="endoscan-sim-hardware",
            daemon=True,
            args=(
                config.instrument_data(),
                simulation.model_dump(mode="json"),
                seed,
                clock.epoch_perf_s,
                layout,
                self.commands,
            ),
        )
        self._process.start()
        self._wait_ready()

    def _wait_ready(self) -> None:
        """Wait until the child says it runs (its loop's first step), for as long as START_TIMEOUT_S allows.

        Start-up is the child's own work (a spawned interpreter importing numpy and OpenCV, then the phantom's
        tissue made around the centre), a second or two on an idle machine and several times that when other
        processes hold the cores. Readiness, not a fixed time, ends the wait; the limit only catches a child that
        will never be ready, and a child that exits is reported at once with its exit code.
        """
        started_s = time.monotonic()
        next_progress_s = _PROGRESS_EVERY_S
        while self.state[STATE_ALIVE] == 0.0:
            waited_s = time.monotonic() - started_s
            if waited_s >= next_progress_s:
                # Whoever waits (an operator at `endoscan serve`, a service log) sees it is starting, not hung.
                log.warning(
                    "the simulated instrument's process is still starting after %.0f s (waiting up to %.0f s; "
                    "the computer is busy)",
                    waited_s,
                    START_TIMEOUT_S,
                )
                next_progress_s += _PROGRESS_EVERY_S
            if not self._process.is_alive():
                code = self._process.exitcode
                self.close()
                raise RuntimeError(f"the simulated instrument's process did not start: it exited (code {code})")
            if waited_s > START_TIMEOUT_S:
                self.close()
                raise RuntimeError(
                    f"the simulated instrument's process did not start: not ready after {START_TIMEOUT_S:.0f} s "
                    "(it was still starting; is the machine overloaded?)"
                )
            time.sleep(_READY_POLL_S)
        log.info("the simulated instrument's process is ready after %.1f s", time.monotonic() - started_s)

    def _create(
        self, name: str | None, shape: tuple[int, ...], dtype: str
    ) -> tuple[shared_memory.SharedMemory, np.ndarray]:
        memory, array = shared_block(name, shape, dtype, create=True)
        self._blocks.append(memory)
        return memory, array

    @property
    def alive(self) -> bool:
        return self._process.is_alive() and self.state[STATE_ALIVE] == 1.0

    def close(self) -> None:
        if self._process.is_alive():
            self.commands.put(("stop",))
            self._process.join(timeout=5.0)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join(timeout=2.0)
        for memory in self._blocks:
            memory.close()
            memory.unlink()
        self._blocks.clear()


class _SetpointRing:
    """Writes set-values into the child's ring, continuing from the count already published there (so a writer in
    another process can take over from this one)."""

    def __init__(self, ring: np.ndarray, v_limit_v: float, alive: Callable[[], bool]) -> None:
        self._ring = ring
        self._limit_v = v_limit_v
        self._alive = alive
        self._written = int(ring[SETPOINT_SLOTS, 0])

    def write_v(self, v1_v: float, v2_v: float, t_s: float) -> None:
        if not (math.isfinite(v1_v) and math.isfinite(v2_v)):
            raise ValueError(f"analog output refused a non-finite voltage ({v1_v}, {v2_v})")
        if not self._alive():
            raise RuntimeError("the simulated instrument stopped responding")
        ring = self._ring
        ring[self._written % SETPOINT_SLOTS] = (
            t_s,
            min(max(v1_v, -self._limit_v), self._limit_v),
            min(max(v2_v, -self._limit_v), self._limit_v),
        )
        self._written += 1
        ring[SETPOINT_SLOTS, 0] = self._written  # published after the sample: the child never reads a torn one


class ProcessAnalogOut:
    """The DAQ outputs: set-values queued with their output times, as a hardware-timed analog output buffer."""

    def __init__(self, hardware: SimHardwareProcess, v_limit_v: float) -> None:
        self._hardware = hardware
        self._limit_v = v_limit_v
        self._ring = _SetpointRing(hardware.setpoint, v_limit_v, lambda: hardware.alive)
        self._handed_over = False

    def write_v(self, v1_v: float, v2_v: float, t_s: float) -> None:
        if self._handed_over:
            raise RuntimeError("the analog outputs were handed over to the control loop's process")
        self._ring.write_v(v1_v, v2_v, t_s)

    def hand_over(self) -> SetpointRingOpener:
        self._handed_over = True
        layout = self._hardware.layout
        return SetpointRingOpener(layout.setpoint_name, layout.state_name, self._limit_v)


@dataclass(frozen=True)
class SetpointRingOpener:
    """Opens the set-value ring from another process (the control loop's): an AnalogOutOpener."""

    setpoint_name: str
    state_name: str
    v_limit_v: float

    def open(self) -> SetpointRingOut:
        return SetpointRingOut(self)


class SetpointRingOut:
    """The set-value ring as seen from another process; it is then the ring's only writer."""

    def __init__(self, opener: SetpointRingOpener) -> None:
        self._setpoint_memory, setpoint = shared_block(
            opener.setpoint_name, (SETPOINT_SLOTS + 1, 3), "float64", create=False
        )
        self._state_memory, state = shared_block(opener.state_name, (STATE_FIELDS,), "float64", create=False)
        self._ring = _SetpointRing(setpoint, opener.v_limit_v, lambda: state[STATE_ALIVE] == 1.0)

    def write_v(self, v1_v: float, v2_v: float, t_s: float) -> None:
        self._ring.write_v(v1_v, v2_v, t_s)

    def close(self) -> None:
        del self._ring
        self._setpoint_memory.close()
        self._state_memory.close()


class ProcessMotorAxes:
    def __init__(self, hardware: SimHardwareProcess) -> None:
        self._hardware = hardware

    def measured_deg(self) -> tuple[float, float]:
        state = self._hardware.state
        return float(state[STATE_A1]), float(state[STATE_A2])


class ProcessCamera:
    """Delivers the simulated camera's frames in order from its ring of FRAME_SLOTS buffers; frames the engine did
    not take before the ring came round are lost, as a real camera driver's are when its buffers run out."""

    def __init__(self, hardware: SimHardwareProcess, fps: float, um_per_px: float) -> None:
        self._hardware = hardware
        self._fps = fps
        self._um_per_px = um_per_px
        self._last_index = -1

    @property
    def fps(self) -> float:
        return self._fps

    def grab(self, t_s: float) -> Frame | None:
        newest = int(self._hardware.frame_meta[FRAME_SLOTS, 0]) - 1
        if newest <= self._last_index:
            return None
        # The oldest frame not taken yet, as a camera driver's buffer queue delivers them; one the child may be
        # overwriting (a full ring behind) is skipped.
        index = max(self._last_index + 1, newest - FRAME_SLOTS + 2)
        slot = index % FRAME_SLOTS
        meta = self._hardware.frame_meta
        pixels = self._hardware.frames[slot].copy()
        t_acq_s, camera_seq = float(meta[slot, 1]), int(meta[slot, 2])
        if int(meta[slot, 0]) != index:  # overwritten while copying: it is lost, the next one is taken next time
            self._last_index = index
            return None
        self._last_index = index
        return Frame(seq=camera_seq, t_acq_s=t_acq_s, pixels=pixels, um_per_px=self._um_per_px)


class ProcessLaser(DaqTriggerLaser):
    """The laser driver on the simulated hardware's trigger: the same DaqTriggerLaser as on the PCIe-6321, with the
    simulator's own controls (the enable input, as the operator's key) and records (pulses the hardware delivered)."""

    def __init__(self, hardware: SimHardwareProcess, laser: LaserConfig) -> None:
        super().__init__(SimPulseTrigger(hardware.laser, laser.watchdog_ms / 1000.0), laser)
        self._hardware = hardware

    def set_enable(self, closed: bool) -> None:
        """Close or open the laser's hardware-enable input; returns once the hardware reads it so."""
        self._hardware.commands.put(("laser_enable", bool(closed)))
        deadline = time.monotonic() + _OPERATOR_WAIT_S
        while self.interlock_ok() != closed and time.monotonic() < deadline:
            time.sleep(0.002)

    @property
    def pulses_delivered(self) -> int:
        return int(self._hardware.laser[LASER_PULSE_COUNT])

    def pulse_records(self) -> list[PulseRecord]:
        """Every pulse as the hardware timed it (its own clock): for tests and tools, never the engine."""
        return pulse_records(self._hardware.laser, self._hardware.pulses)


class ProcessOperator:
    def __init__(self, hardware: SimHardwareProcess) -> None:
        self._hardware = hardware

    def _wait_lifted(self, lifted: bool) -> None:
        deadline = time.monotonic() + _OPERATOR_WAIT_S
        while (self._hardware.state[STATE_LIFTED] == 1.0) != lifted and time.monotonic() < deadline:
            time.sleep(0.002)

    def lift_probe(self) -> None:
        self._hardware.commands.put(("lift",))
        self._wait_lifted(True)

    def lower_probe(self) -> None:
        self._hardware.commands.put(("lower",))
        self._wait_lifted(False)

    def stop_stage(self) -> None:
        self._hardware.commands.put(("stage", False))

    def start_stage(self) -> None:
        self._hardware.commands.put(("stage", True))


class ProcessTruth:
    """Ground truth from the child's rings: for tools and tests only."""

    def __init__(self, hardware: SimHardwareProcess) -> None:
        self._hardware = hardware

    def probe_on_tissue_at(self, t_s: float) -> np.ndarray:
        ring = self._hardware.truth
        count = int(ring[TRUTH_SLOTS, 0])
        n = min(count, TRUTH_SLOTS)
        if n == 0:
            return np.zeros(2)
        order = (np.arange(count - n, count)) % TRUTH_SLOTS
        rows = ring[order].copy()
        times = rows[:, 0]
        index = int(np.searchsorted(times, t_s))
        if index <= 0:
            return rows[0, 1:3]
        if index >= n:
            return rows[-1, 1:3]
        t0, t1 = times[index - 1], times[index]
        w = (t_s - t0) / (t1 - t0) if t1 > t0 else 0.0
        return rows[index - 1, 1:3] + w * (rows[index, 1:3] - rows[index - 1, 1:3])

    @property
    def probe_on_tissue_um(self) -> np.ndarray:
        ring = self._hardware.truth
        count = int(ring[TRUTH_SLOTS, 0])
        return ring[(count - 1) % TRUTH_SLOTS, 1:3].copy() if count else np.zeros(2)

    @property
    def laser_shots(self) -> list[LaserShot]:
        shots = self._hardware.shots
        count = int(shots[MAX_SHOTS, 0])
        return [
            LaserShot(float(r[0]), (float(r[1]), float(r[2])), (float(r[3]), float(r[4])))
            for r in shots[: min(count, MAX_SHOTS)]
        ]
