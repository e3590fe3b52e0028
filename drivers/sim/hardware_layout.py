"""The shared memory between the simulated hardware's process and the engine's: names, shapes and fields, and the
commands the engine's side queues for the hardware's loop.

Both sides of the simulated hardware use it: the parent's handle and proxies (drivers.sim.hardware_process) and the
child's loop (drivers.sim.hardware_main). See drivers.sim.hardware_process for what each block holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np

FRAME_SLOTS = 8
TRUTH_SLOTS = 4096
MAX_SHOTS = 64
SETPOINT_SLOTS = 256
"""Set-values buffered for the child: a quarter second at 1 kHz, far more than a frame render holds its loop up."""
STATE_FIELDS = 5
STATE_T, STATE_A1, STATE_A2, STATE_LIFTED, STATE_ALIVE = range(STATE_FIELDS)

#: An event for the hardware's loop: ("stop",), ("lift",), ("lower",), ("stage", running), ("motors_powered",
#: powered) or ("laser_enable", closed). Set-values and the laser trigger's requests go through shared memory
#: instead: set-values being many and periodic, the laser's so that a console in any process can drive it.
HardwareCommand = tuple[str] | tuple[str, float]

MAX_PULSES = 64
"""Laser pulses the hardware keeps a record of (rise, fall, what ended it); later ones overwrite the oldest."""
PULSE_FIELDS = 4
PULSE_RISE, PULSE_FALL, PULSE_ENDED_BY, PULSE_LENGTH = range(PULSE_FIELDS)
"""A pulse record: rise and fall in the hardware's time (fall NaN while high), what ended it (a PulseEnd), and the
length the console asked for."""

LASER_FIELDS = 17
(
    LASER_WATCHDOG_S,  # console: the watchdog's timeout, 0 until the console arms it
    LASER_FEED_T,  # console: the time of its newest watchdog feed (the shared clock)
    LASER_FIRE_SEQ,  # console: fire requests so far; the request's time and pulse length are written first
    LASER_FIRE_T,
    LASER_FIRE_PULSE_S,
    LASER_STOP_SEQ,  # console: "drive the trigger low now" requests so far
    LASER_REARM_SEQ,  # console: re-arm (clear the watchdog's latch) requests so far
    LASER_ENABLE,  # hardware: the laser's hardware-enable input, 1 closed
    LASER_LINE,  # hardware: the trigger line, 1 high
    LASER_FIRE_ACK,  # hardware: the fire, stop and re-arm requests it has taken
    LASER_STOP_ACK,
    LASER_REARM_ACK,
    LASER_EXPIRED,  # hardware: 1 while the watchdog's latch holds the laser off
    LASER_EXPIRED_AT_S,
    LASER_PULSE_COUNT,  # hardware: pulses started so far (records in the pulse ring)
    LASER_REFUSED,  # hardware: fire requests it refused (latched, enable open, pulse in progress)
    LASER_MAX_FEED_AGE_S,  # hardware: the oldest the newest feed has been at a step, while armed (to size the timeout)
) = range(LASER_FIELDS)


@dataclass(frozen=True)
class Layout:
    """Names and shapes of the shared blocks, handed to the child."""

    frame_shape: tuple[int, int]
    frame_dtype: str
    frames_name: str
    meta_name: str
    state_name: str
    setpoint_name: str
    truth_name: str
    shots_name: str
    laser_name: str
    pulses_name: str


def shared_block(
    name: str | None, shape: tuple[int, ...], dtype: str, create: bool
) -> tuple[shared_memory.SharedMemory, np.ndarray]:
    """A shared-memory block as an array: created (zeroed) by the parent, attached by name in the child."""
    size = int(np.prod(shape)) * np.dtype(dtype).itemsize
    memory = shared_memory.SharedMemory(name=name, create=create, size=size if create else 0)
    array = np.ndarray(shape, dtype=dtype, buffer=memory.buf)
    if create:
        array[...] = 0
    return memory, array
