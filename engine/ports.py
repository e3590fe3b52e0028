"""The engine's ports: what the engine needs from each kind of device, and the frame a camera delivers.

The engine defines these and drives only them; the simulator (drivers.sim) and the hardware drivers (drivers.*)
implement them, so the engine cannot tell them apart and imports nothing from drivers/. Units are in the names:
volts out, motor angles in degrees, times in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True, slots=True)
class Frame:
    """One camera frame with the metadata every consumer needs.

    pixels: 2-D (rows, columns) uint8 or uint16 as the camera delivers it, row 0 at the top (image y down).
    t_acq_s: acquisition time (middle of the exposure) on the instrument's clock.
    um_per_px: size on the tissue of one camera pixel.
    """

    seq: int
    t_acq_s: float
    pixels: np.ndarray
    um_per_px: float


class AnalogOut(Protocol):
    """Two analog setpoint channels (one per motor controller), written at the control rate."""

    def write_v(self, v1_v: float, v2_v: float, t_s: float) -> None:
        """Apply the two voltages at time t_s (already clamped by the caller to the configured range)."""
        ...


class AnalogOutOpener(Protocol):
    """A picklable recipe that opens the same analog outputs again in another process."""

    def open(self) -> AnalogOut: ...


@runtime_checkable
class HandoverAnalogOut(AnalogOut, Protocol):
    """Analog outputs that another process can take over: live, the engine then runs its 1 kHz loop in a process of
    its own (engine.control_process), which opens the outputs with the recipe and is from then on their only
    writer."""

    def hand_over(self) -> AnalogOutOpener:
        """Release the outputs for another process (this object writes no more) and say how to open them there."""
        ...


class Camera(Protocol):
    """A frame source at the probe's frame rate."""

    @property
    def fps(self) -> float: ...

    def grab(self, t_s: float) -> Frame | None:
        """The frame acquired up to t_s, or None if no new frame is due yet."""
        ...


class MotorAxes(Protocol):
    """The two servo axes' motor controllers: their power stages, the encoders' zero, fault reset, and the readback
    (motor output-shaft angles in degrees). The set-values reach the motors through AnalogOut, not here.

    The commands may take a few bus round trips (milliseconds); the engine calls them from the thread of the command
    that needs them, never from its control loop. Each raises, naming the controller, when it cannot be done.
    """

    def power_on(self) -> None:
        """Both drives to operation: the axes then follow their analog set-values."""
        ...

    def power_off(self) -> None:
        """Both power stages off (a drive in fault stays in fault); the axes are no longer driven."""
        ...

    def home(self) -> None:
        """Take the present position as the encoders' zero; only with the drives off, the mechanism at rest."""
        ...

    def reset_fault(self) -> None:
        """Clear the drives' faults; they end with their power stages off."""
        ...

    def measured_deg(self) -> tuple[float, float]:
        """The newest encoder angles. Raises when the readback is missing or stale, and once for each fault a
        controller reported since the last call, so that the reader (the engine's control loop) faults on it."""
        ...


@dataclass(frozen=True, slots=True)
class LaserHealth:
    """What the laser reports at each keep_alive(): why its hardware holds it off by itself (its watchdog expired;
    None otherwise: a shut_off() latch is the engine's own and not reported back), and how many pulses the
    hardware-enable input has cut short since it was opened."""

    latched_off: str | None
    pulses_cut_short: int


class Laser(Protocol):
    """A laser that fires exactly one configured pulse per fire() call, timed by its hardware, and that drops its
    trigger and latches itself off when the console stops calling keep_alive() (a hardware watchdog)."""

    def interlock_ok(self) -> bool:
        """The hardware enable input: False means the laser must not be armed."""
        ...

    def fire(self, t_s: float) -> None:
        """Start one pulse now; returns at once, the hardware ends the pulse. Raises when it cannot."""
        ...

    def keep_alive(self, t_s: float) -> LaserHealth:
        """Feed the watchdog (from every control tick, so that a hung engine stops feeding it) and check a pulse in
        progress against the enable input (an open input ends it at once)."""
        ...

    def shut_off(self, reason: str) -> None:
        """Drive the trigger low now and refuse to fire until rearm() (e-stop, fault)."""
        ...

    def rearm(self) -> None:
        """Clear shut_off()'s and the watchdog's latch (the engine's reset)."""
        ...
