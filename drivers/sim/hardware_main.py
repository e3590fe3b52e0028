"""What runs in the simulated hardware's own process: the physics at the DAQ rate and the camera at the probe's.

The parent side (drivers.sim.hardware_process) starts this in a spawned child with the names of the shared blocks
(drivers.sim.hardware_layout); the loop here applies the set-values the engine queued, publishes the encoder angles,
the ground truth and each frame as it is exposed, steps the laser trigger's hardware (drivers.sim.laser_hardware)
on the console's requests in shared memory, and takes the commands that are events (lift, stop, the motor
controllers' power stages, the laser's enable input) from the queue.
"""

from __future__ import annotations

import gc
import logging
import multiprocessing as mp
import os
import queue
import time
from multiprocessing import shared_memory
from typing import Any

import cv2
import numpy as np

from drivers.sim.config import SimulationConfig
from drivers.sim.hardware_layout import (
    FRAME_SLOTS,
    LASER_FIELDS,
    MAX_PULSES,
    MAX_SHOTS,
    PULSE_FIELDS,
    SETPOINT_SLOTS,
    STATE_A1,
    STATE_A2,
    STATE_ALIVE,
    STATE_FIELDS,
    STATE_LIFTED,
    STATE_T,
    TRUTH_SLOTS,
    HardwareCommand,
    Layout,
    shared_block,
)
from drivers.sim.laser_hardware import SimLaserHardware
from drivers.sim.physics import build_sim_physics
from engine.config import InstrumentConfig, parse_model

log = logging.getLogger(__name__)

PREFETCH_HALF_WIDTH_UM = 1300.0
"""Tissue made before the hardware starts: a 1.1 mm scan anywhere near the centre, with drag and stage motion."""


def run_hardware(
    instrument_data: dict[str, Any],
    simulation_data: dict[str, Any],
    seed: int | None,
    epoch_perf_s: float,
    layout: Layout,
    commands: mp.Queue[HardwareCommand],
) -> None:
    """The simulated hardware's loop: physics at the DAQ rate, a frame at each exposure end, commands as they come.

    The configuration arrives as JSON data (InstrumentConfig.instrument_data and the simulation's section), parsed
    back here as strictly as the file was.
    """
    config = parse_model(InstrumentConfig, instrument_data, source="simulated hardware")
    simulation = parse_model(SimulationConfig, simulation_data, source="simulated hardware: simulation")
    blocks: list[shared_memory.SharedMemory] = []

    def attach(name: str, shape: tuple[int, ...], dtype: str) -> np.ndarray:
        memory, array = shared_block(name, shape, dtype, create=False)
        blocks.append(memory)
        return array

    frames = attach(layout.frames_name, (FRAME_SLOTS, *layout.frame_shape), layout.frame_dtype)
    meta = attach(layout.meta_name, (FRAME_SLOTS + 1, 3), "float64")
    state = attach(layout.state_name, (STATE_FIELDS,), "float64")
    setpoint = attach(layout.setpoint_name, (SETPOINT_SLOTS + 1, 3), "float64")
    truth = attach(layout.truth_name, (TRUTH_SLOTS + 1, 3), "float64")
    shots = attach(layout.shots_name, (MAX_SHOTS + 1, 5), "float64")
    laser_block = attach(layout.laser_name, (LASER_FIELDS,), "float64")
    pulses = attach(layout.pulses_name, (MAX_PULSES, PULSE_FIELDS), "float64")

    def now_s() -> float:
        return time.perf_counter() - epoch_perf_s

    sim = build_sim_physics(config, simulation, seed=seed)
    world = sim.world
    world.tissue.prefetch(PREFETCH_HALF_WIDTH_UM)
    # Beyond the prefetched tissue, tiles are made ahead of the probe in a thread rather than in a frame's time.
    world.tissue.render_in_background()
    # One OpenCV thread: on a machine whose cores the console's processes share, a second one adds more CPU time
    # than it saves wall time. And the start-up's objects frozen out of the garbage collector, whose full passes
    # over them took 20-30 ms of the loop's time.
    cv2.setNumThreads(1)
    gc.freeze()
    world.step_to(now_s())
    world.settle(0.0)
    camera = sim.camera
    camera.restart()

    def deliver_pulse(rise_s: float, pulse_s: float) -> None:
        shot = world.fire_laser(max(rise_s, world.t_s) + pulse_s / 2.0)
        index = int(shots[MAX_SHOTS, 0])
        if index < MAX_SHOTS:
            shots[index] = (shot.t_s, *shot.spot_drive_um, *shot.spot_tissue_um)
        shots[MAX_SHOTS, 0] = index + 1

    laser = SimLaserHardware(laser_block, pulses, deliver_pulse)
    period_s = 1.0 / config.rates.daq_hz
    next_s = now_s()
    frames_written = 0
    truth_count = 0
    setpoints_read = 0
    parent_pid = os.getppid()
    state[STATE_ALIVE] = 1.0
    try:
        while True:
            if os.getppid() != parent_pid:  # a killed console must not leave its instrument running
                log.warning("the console's process is gone: the simulated instrument stops")
                break
            try:
                command = commands.get_nowait()
            except queue.Empty:
                command = None
            match command:
                case ("stop",):
                    break
                case ("lift",):
                    world.set_probe_lifted(True)
                    state[STATE_LIFTED] = 1.0
                case ("lower",):
                    world.set_probe_lifted(False)
                    state[STATE_LIFTED] = 0.0
                case ("stage", running):
                    world.set_stage_running(bool(running))
                case ("motors_powered", powered):  # the motor controllers, in the engine's process
                    world.axes.enabled = bool(powered)
                case ("laser_enable", closed):  # the operator's key or a door switch on the enable input
                    laser.set_enable(bool(closed), now_s())
            t = now_s()
            laser.step(t)
            setpoints_written = int(setpoint[SETPOINT_SLOTS, 0])
            setpoints_read = max(setpoints_read, setpoints_written - SETPOINT_SLOTS)
            while setpoints_read < setpoints_written:
                t_out, v1, v2 = setpoint[setpoints_read % SETPOINT_SLOTS]
                world.step_to(min(max(float(t_out), world.t_s), t))
                world.axes.set_volts(float(v1), float(v2))
                setpoints_read += 1
            world.step_to(t)
            angles = world.axes.measured_deg()
            state[STATE_A1], state[STATE_A2] = angles
            state[STATE_T] = world.t_s
            position = world.probe_on_tissue_um
            truth[truth_count % TRUTH_SLOTS] = (world.t_s, position[0], position[1])
            truth_count += 1
            truth[TRUTH_SLOTS, 0] = truth_count
            frame = camera.grab(t)
            if frame is not None:
                slot = frames_written % FRAME_SLOTS
                meta[slot, 0] = -1
                frames[slot] = frame.pixels
                meta[slot] = (frames_written, frame.t_acq_s, frame.seq)
                frames_written += 1
                meta[FRAME_SLOTS, 0] = frames_written
            next_s += period_s
            delay = next_s - now_s()
            if delay > 0:
                time.sleep(delay)
            else:
                next_s = now_s()
    finally:
        state[STATE_ALIVE] = 0.0
        for memory in blocks:
            memory.close()
