"""The simulated instrument's motor controllers, reached through CANopen exactly as the real ones are.

SimCanopenMotors puts two FaulhaberControllerSim (can.node_ids) and the real master (FaulhaberMotors) on a
python-can virtual channel unique to the instance, so that several instruments or tests in one process never hear
each other. The interface is always `virtual` here, whatever can.interface names for the real instrument.

Coupling with the simulated mechanics: the analog set-values still come from the simulated DAQ; the controllers read
them, gate the motion on Operation Enabled and report the position through an AxesDrive (ServoAxesDrive for the
in-process world, drivers.sim.process_channel.ProcessAxesDrive for the simulated hardware process), so the
axes do not move before power_on().

Time, the one real difficulty: CAN is wall-clock (canopen's notifier threads, python-can's cyclic tasks), while a
simulated world on a VirtualClock runs faster or slower than the wall clock.
  - free-running (stepped=False): controllers and master keep their own timer threads on the wall clock, as real
    controllers and the master on real hardware do (the driver's own tests);
  - stepped (stepped=True): nothing keeps time of its own. on_time(t_s) is called as time advances; at each status
    period (1 / rates.can_status_hz) the master does its cyclic work (position queries, guard requests, waiting for
    their answers, supervision) and then the controllers tick (life guarding, the statusword), all at that instant.
    The master's clock (given by the caller) is the same time, so readback and guarding ages are measured in it.
    In process on a VirtualClock the world calls on_time after each physics step: frames cross the bus in wall
    time, near-instantly, while the world's time stands still, so the engine reads the position of that very status
    period, deterministically. Live (the simulated hardware process), start_stepping() calls it from one thread on
    the engine's RealClock: the simulated controllers share the engine's processor, unlike real ones, and with
    timer threads of their own a loaded machine would starve some of them and not others (a guard request sent
    late looks like a lost master to the controller); stepped from one thread, a pause delays the whole exchange
    together and is not mistaken for a fault, while a controller that falls silent still is one.

Use from drivers/sim/instrument.py:
    motors = SimCanopenMotors(ServoAxesDrive(world.axes, config.actuator), config, can, clock=world_clock,
                              stepped=True)
    world.step_listeners.append(motors.on_time)
    motors.start()              # controllers power up; the master brings them up (power stages off)
    motors.power_on()           # the axes now follow the DAQ
    ... motors.measured_deg() ... motors.close()
and live: SimCanopenMotors(ProcessAxesDrive(hardware, ...), config, can, clock=real_clock, stepped=True), then
start() and start_stepping().
"""

from __future__ import annotations

import logging
import threading
import uuid
from pathlib import Path

from drivers.canopen.config import CanConfig
from drivers.canopen.faulhaber_master import ControllerState, FaulhaberMotors, FaultHandler, TimeSource
from drivers.sim.canopen.faulhaber_sim import FaulhaberControllerSim
from drivers.sim.canopen.motor_channel import AxesDrive
from engine.config import InstrumentConfig

logger = logging.getLogger(__name__)

_SCHEDULE_EPS_S = 1e-9


class SimCanopenMotors:
    """engine.ports.MotorAxes of the simulated instrument, over a simulated CANopen bus."""

    def __init__(
        self,
        drive: AxesDrive,
        config: InstrumentConfig,
        can: CanConfig,
        on_fault: FaultHandler | None = None,
        log_file: Path | str | None = None,
        clock: TimeSource | None = None,
        stepped: bool = False,
    ) -> None:
        # Prefixed, so that a configured name like "can0" still gives the logs their channel number.
        channel = f"sim-{uuid.uuid4().hex[:12]}-{can.channel}"
        can_config = can.model_copy(update={"interface": "virtual", "channel": channel})
        self._stepped = stepped
        self._clock = clock
        self._period_s = 1.0 / config.rates.can_status_hz
        self._next_period_s = 0.0
        self._stop_stepping = threading.Event()
        self._stepping: threading.Thread | None = None
        self.controllers = tuple(
            FaulhaberControllerSim(
                node_id,
                drive.channel(axis),
                channel=channel,
                bitrate=can_config.bitrate,
                tick_hz=config.rates.can_status_hz,
                now_s=None if clock is None else clock.now_s,
                stepped=stepped,
                eds_path=can_config.eds_file,
            )
            for axis, node_id in enumerate(can_config.node_ids)
        )
        self.master = FaulhaberMotors(
            config, can_config, on_fault=on_fault, log_file=log_file, clock=clock, stepped=stepped
        )

    def start(self) -> None:
        """Switch the controllers on and bring them up from the master."""
        try:
            for controller in self.controllers:
                controller.start()
            self.master.start()
        except BaseException:
            self.close()
            raise

    def on_time(self, t_s: float) -> None:
        """Stepped: the time is now t_s; run the status period it has reached, if any (see the module docstring)."""
        if t_s + _SCHEDULE_EPS_S < self._next_period_s:
            return
        while t_s + _SCHEDULE_EPS_S >= self._next_period_s:
            self._next_period_s += self._period_s
        self.master.step_to(t_s)
        for controller in self.controllers:
            controller.tick(t_s)

    def start_stepping(self) -> None:
        """Stepped on a real clock: call on_time from a thread of its own at each status period (after start())."""
        if not self._stepped or self._clock is None:
            raise RuntimeError("start_stepping() needs stepped motors and the clock to step them on")
        self._stepping = threading.Thread(
            target=self._step_on_clock, args=(self._clock,), name="sim-can-stepper", daemon=True
        )
        self._stepping.start()

    def _step_on_clock(self, clock: TimeSource) -> None:
        while not self._stop_stepping.wait(max(0.0, self._next_period_s - clock.now_s())):
            try:
                self.on_time(clock.now_s())
            except Exception:  # a failed period must not end the stepping: the supervision would stop with it
                logger.exception("simulated CAN: a status period failed")

    # ------------------------------------------------------------------------------------- engine.ports.MotorAxes

    def power_on(self) -> None:
        self.master.power_on()

    def power_off(self) -> None:
        self.master.power_off()

    def home(self) -> None:
        self.master.home()

    def reset_fault(self) -> None:
        self.master.reset_fault()

    def measured_deg(self) -> tuple[float, float]:
        return self.master.measured_deg()

    def state(self) -> tuple[ControllerState, ControllerState]:
        return self.master.state()

    def close(self) -> None:
        self._stop_stepping.set()
        if self._stepping is not None:
            self._stepping.join()
        self.master.close()
        for controller in self.controllers:
            controller.close()

    def __enter__(self) -> SimCanopenMotors:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
