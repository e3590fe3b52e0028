"""The hardware a DaqTriggerLaser drives: a trigger output that times its own pulse, a watchdog, the enable input.

Two implementations: the PCIe-6321 (drivers.daq.nidaq_laser: a counter output task, a DAQmx watchdog task and a
digital input) and the simulated hardware's process (drivers.sim.laser_channel). Either way the pulse's length is
counted by the hardware, never by the console's scheduling, and the watchdog drives the trigger low if the console
stops feeding it.
"""

from __future__ import annotations

from typing import Protocol


class PulseTrigger(Protocol):
    def enable_closed(self) -> bool:
        """The laser's hardware-enable input now (True: the laser may emit)."""
        ...

    def start_pulse(self, pulse_s: float, t_s: float) -> None:
        """Have the hardware raise the trigger and drop it pulse_s later on its own time base; returns at once."""
        ...

    def pulse_running(self) -> bool:
        """True from start_pulse() until the hardware has dropped the trigger."""
        ...

    def stop_pulse(self) -> None:
        """Drive the trigger low now (a pulse in progress ends)."""
        ...

    def feed_watchdog(self, t_s: float) -> None:
        """The console is alive at t_s: the watchdog's timer starts again."""
        ...

    def watchdog_expired(self) -> bool:
        """True once the watchdog expired: the hardware holds the trigger low until rearm_watchdog()."""
        ...

    def rearm_watchdog(self) -> None:
        """Clear the watchdog's expiry; its timer starts again."""
        ...
