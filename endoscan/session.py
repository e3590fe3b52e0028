"""The instrument session: the configured instrument (real or simulated, endoscan.devices) and an engine on it.

The composition root builds one session per run: the command line's headless procedures (endoscan.procedures) on a
VirtualClock, deterministic and as fast as the CPU allows, or live on the RealClock, where `endoscan serve` hands it
to the console server. The session owns what it opened and closes all of it, so that no instrument process or
thread outlives it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from drivers.sim.instrument import SimInstrument
from endoscan.configuration import EndoscanConfig
from endoscan.devices import DeviceUnavailable, InstrumentDevices, open_devices
from engine.clock import Clock, RealClock, VirtualClock
from engine.engine import Engine
from engine.instrument_state import Decision, InstrumentState
from engine.process_setup import use_one_opencv_thread

S = InstrumentState


class SessionError(RuntimeError):
    """The instrument could not be opened, or a step commanded on it did not happen; the message says which and
    why (one line, shown by the command line without a traceback)."""


@dataclass
class InstrumentSession:
    """An engine on the configured instrument, its clock, and what opened its devices."""

    engine: Engine
    clock: Clock
    realtime: bool
    """Live on the RealClock (the engine started, its threads and control process running), else on a
    VirtualClock that advances only when the session waits."""
    devices: InstrumentDevices | None = None
    """What opened the engine's devices (endoscan.devices), closed with the session."""
    sim: SimInstrument | None = None
    """The simulated instrument when [devices] names any "sim" device: its operator and ground truth, for tools
    and tests, never for the engine. Closed with the session when no devices are given."""
    device_backends: Mapping[str, str] = field(default_factory=dict)
    """Which driver backs each device ([devices]: motors, daq, camera, laser -> "sim", "canopen", ...), as the
    console shows it."""

    def wait(self, condition: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Let the instrument run until condition() holds; SessionError naming `what` after timeout_s, or at once
        when the instrument faults or is e-stopped meanwhile."""
        if self.realtime:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                if condition():
                    return
                self._check_not_faulted(what)
                time.sleep(0.01)
        elif self.engine.run_until(lambda: condition() or self._stopped(), timeout_s, step_s=0.1) and condition():
            return
        self._check_not_faulted(what)
        if not condition():
            raise SessionError(f"{what}: not done after {timeout_s:g} s (state {self.engine.state.current.value})")

    def _stopped(self) -> bool:
        return self.engine.state.current in (S.fault, S.estop)

    def _check_not_faulted(self, what: str) -> None:
        if self._stopped():
            cause = self.engine.state.state_snapshot().fault_cause
            raise SessionError(f"{what}: instrument in {self.engine.state.current.value} ({cause})")

    def require(self, decision: Decision, what: str) -> None:
        """SessionError with the engine's reason when it refused the command `what`."""
        if not decision.accepted:
            raise SessionError(f"{what} refused: {decision.reason}")

    def ready(self) -> bool:
        return self.engine.state.current is S.ready

    def close(self) -> None:
        """Stop the live engine, then close the devices (the simulated instrument with them)."""
        if self.realtime:
            self.engine.stop()
        if self.devices is not None:
            self.devices.close()
        elif self.sim is not None:
            self.sim.close()


def build_session(
    config: EndoscanConfig, realtime: bool = False, calibration_dir: Path | None = None
) -> InstrumentSession:
    """The instrument [devices] names (endoscan.devices: the simulated one by default, its motors behind the CANopen
    driver) and an engine on it, nothing commanded yet; live (realtime) the engine is started.

    The specimen stage is stopped: phi fitted while the tissue moves would be tilted by the motion (and the servo
    would then steer a rotated path), so the stage is started for the experiment once the probe is calibrated.
    The console server (`endoscan serve`) runs this live and leaves the procedure to its clients.
    """
    clock: Clock = RealClock() if realtime else VirtualClock()
    try:
        devices = open_devices(config, clock)
    except DeviceUnavailable as error:
        raise SessionError(f"opening the instrument: {error}") from None
    try:
        use_one_opencv_thread()
        engine = Engine(config, devices, clock, calibration_dir=calibration_dir)
    except BaseException:
        devices.close()
        raise
    if devices.sim is not None:
        devices.sim.operator.stop_stage()
    if realtime:
        engine.start()
    backends = {name: backend.value for name, backend in config.devices.model_dump().items()}
    return InstrumentSession(engine, clock, realtime, devices, devices.sim, backends)
