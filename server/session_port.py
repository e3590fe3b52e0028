"""What the console server needs of the instrument session it serves: the engine, the simulated instrument's
operator when there is one (for the simulation-only REST actions), and close().

The composition root (`endoscan serve`) builds the session (real or simulated devices, a live engine) and hands the
server a factory for it; the server defines only this interface, so it depends on no particular instrument.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Protocol

from engine.engine import Engine


class SimulatedOperator(Protocol):
    """What the person at the simulated instrument does that no driver commands (POST /api/sim/*)."""

    def lift_probe(self) -> None: ...

    def lower_probe(self) -> None: ...

    def start_stage(self) -> None: ...

    def stop_stage(self) -> None: ...


class SimulatedInstrument(Protocol):
    @property
    def operator(self) -> SimulatedOperator: ...


class ServedSession(Protocol):
    """An engine on the configured instrument, live (started) when handed to the server, which closes it at the end."""

    @property
    def engine(self) -> Engine: ...

    @property
    def sim(self) -> SimulatedInstrument | None:
        """The simulated instrument when any device is simulated, else None (real hardware)."""
        ...

    @property
    def device_backends(self) -> Mapping[str, str]:
        """Which driver backs each device (motors, daq, camera, laser -> "sim", "canopen", "nidaq", ...)."""
        ...

    def close(self) -> None: ...


SessionFactory = Callable[[], ServedSession]
"""Builds the session when the server starts: after the database is open, so that every engine event is recorded."""
