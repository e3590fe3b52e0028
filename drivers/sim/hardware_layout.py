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
STATE_FIELDS = 6
STATE_T, STATE_A1, STATE_A2, STATE_LIFTED, STATE_PULSES, STATE_ALIVE = range(STATE_FIELDS)

#: An event for the hardware's loop: ("stop",), ("lift",), ("lower",), ("stage", running), ("motors_powered",
#: powered) or ("fire", t_s). Set-values go through shared memory instead, being many and periodic.
HardwareCommand = tuple[str] | tuple[str, float]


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
