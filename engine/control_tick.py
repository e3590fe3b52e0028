"""The work of each 1 kHz control tick, wherever the tick runs (engine.runner).

Planned point of the current motion program + the servo's correction -> engine.setpoint (clamped to the linear
workspace, inverse kinematics, volts) -> analog output: that part runs here on a VirtualClock or a thread, or in the
control loop's own process live (engine.control_process). The rest of the tick always runs here, from the set-point
it sent: the encoder readback, the running scan's sample, the laser interlock and the laser's watchdog feed, phase
changes that follow from time, the deadlines (engine.deadlines) and telemetry. Anything a driver raises becomes a
fault, and so does a deadline passed: a motion, settle, routine, aim or pulse that did not end in time. A camera
that delivers no frame for the deadline of one frame period in a state that works on the frames is late (a warning)
and gone only at camera_gone_fault_s (engine.camera_watch).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from engine.acquisition import Acquisition
from engine.camera_watch import CameraWatch
from engine.config import InstrumentConfig
from engine.control_timing import LoopTimingStats
from engine.deadlines import DeadlineWatch
from engine.engine_devices import EngineDevices
from engine.instrument_state import Command, InstrumentState, InstrumentStateMachine
from engine.kinematics_tables import kinematics_tables
from engine.laser_interlock import LaserInterlock
from engine.motion import MotionProgram
from engine.motion_control import MotionControl
from engine.publish import Topic
from engine.readouts import telemetry_sample
from engine.scan_controller import ScanController
from engine.scan_record import ScanStatus
from engine.servo import VisualServo
from engine.setpoint import SetpointKernel
from engine.targeting import Targeting
from engine.telemetry import Telemetry

S = InstrumentState
C = Command

_WORKS_ON_FRAMES = frozenset({S.calibrating, S.scanning})
"""States whose work stops without camera frames: a camera that stops delivering in them is late, then gone (in
calibrating while the routine waits for frames; the laser's aim has its own wait for a frame taken at rest,
engine.targeting)."""


class ControlTick:
    """Owns only the newest encoder readback (its own: no other thread reads it) and the kinematics it computes
    with; it reads and advances the engine's parts, taking the engine's lock (MotionControl.lock) for what it shares
    with the acquisition and the commands."""

    def __init__(
        self,
        config: InstrumentConfig,
        devices: EngineDevices,
        motion: MotionControl,
        scans: ScanController,
        targeting: Targeting,
        acquisition: Acquisition,
        servo: VisualServo,
        interlock: LaserInterlock,
        state: InstrumentStateMachine,
        deadlines: DeadlineWatch,
        camera_watch: CameraWatch,
        telemetry: Topic[Telemetry],
        loop_stats: Callable[[], LoopTimingStats],
        readback_every_ticks: int,
        telemetry_every_ticks: int,
        fault: Callable[[str], None],
    ) -> None:
        self._forward_table = kinematics_tables(config)[1]
        self._setpoint_kernel = SetpointKernel(config)
        self._devices = devices
        self._motion = motion
        self._lock = motion.lock
        self._scans = scans
        self._targeting = targeting
        self._acquisition = acquisition
        self._servo = servo
        self._interlock = interlock
        self._state = state
        self._deadlines = deadlines
        self._camera_watch = camera_watch
        self._frame_period_s = 1.0 / config.active_probe.fps
        self._telemetry = telemetry
        self._loop_stats = loop_stats
        self._readback_every_ticks = readback_every_ticks
        self._telemetry_every_ticks = telemetry_every_ticks
        self._fault = fault
        self._measured_um = np.zeros(2)
        self._measured_t_s = 0.0

    def tick(self, tick: int, t_s: float) -> None:
        """One whole tick: the set-point out, then the rest of the tick's work."""
        with self._lock:
            motion = self._motion.program
            servo_on = self._scans.servo_applies_to(motion)
        planned = motion.setpoint_um(t_s)
        setpoint = self._setpoint_kernel.setpoint(planned, self._servo.correction_at(t_s) if servo_on else np.zeros(2))
        try:
            self._devices.analog_out.write_v(setpoint.v1_v, setpoint.v2_v, t_s)
        except Exception as error:
            self._fault(f"motion drivers: {error}")
            return
        self.after_setpoint(tick, t_s, motion, planned, setpoint.commanded_um, setpoint.excess_um)

    def after_setpoint(
        self,
        tick: int,
        t_s: float,
        motion: MotionProgram,
        planned: np.ndarray,
        commanded: np.ndarray,
        excess: np.ndarray,
    ) -> None:
        """The rest of tick `tick` (deadline t_s) once its set-point is out: readback, records, laser interlock,
        phase changes, telemetry."""
        if excess[0] != 0.0 or excess[1] != 0.0:
            self._servo.notify_clamped(excess)
        read_back = tick % self._readback_every_ticks == 0
        try:
            if read_back:
                self._measured_um = np.array(self._forward_table.tip_um(*self._devices.motors.measured_deg()))
                self._measured_t_s = t_s
            measured = self._measured_um
        except Exception as error:
            self._fault(f"motion drivers: {error}")
            return
        with self._lock:
            self._motion.record_commanded(t_s, commanded)
            if read_back:
                self._motion.record_measured(t_s, measured)
            scan = self._scans.current
            if scan is not None and scan.status is ScanStatus.running:
                est = self._acquisition.last_estimate_drive_um
                ex, ey = (float(est[0]), float(est[1])) if est is not None else (math.nan, math.nan)
                scan.samples.append(
                    (
                        t_s,
                        float(planned[0]),
                        float(planned[1]),
                        float(commanded[0]),
                        float(commanded[1]),
                        ex,
                        ey,
                        float(measured[0]),
                        float(measured[1]),
                    )
                )
        try:
            enable_ok = bool(self._devices.laser.interlock_ok())
            # The laser's hardware watchdog is fed here, by the tick's own work: an engine that hangs or dies stops
            # feeding it, and the hardware drops the trigger and latches the laser off.
            health = self._devices.laser.keep_alive(t_s)
        except Exception as error:
            self._fault(f"laser: {error}")
            return
        self._targeting.on_laser_health(health)
        # Fed every tick, not only when arming is asked for, so the interlock's arm_refusal() (which the operator's
        # display and the aiming procedure wait on) reflects the hardware enable input as it is now.
        self._interlock.hardware_enable_ok = enable_ok
        self._interlock.update_position(measured, self._measured_t_s)
        self._interlock.tick(t_s)
        self._advance_programs(t_s, motion)
        self._check_deadlines(t_s)
        if tick % self._telemetry_every_ticks == 0:
            self._telemetry.publish(
                telemetry_sample(
                    t_s,
                    self._state,
                    planned,
                    commanded,
                    measured,
                    self._acquisition,
                    self._servo,
                    self._loop_stats(),
                    self._scans.current,
                    self._interlock,
                )
            )

    def _check_deadlines(self, t_s: float) -> None:
        """A deadline passed, or the camera's ladder (engine.camera_watch) while the state works on frames."""
        expired = self._deadlines.expired(t_s)
        if expired is not None:
            self._fault(expired.cause)
            return
        snapshot = self._state.state_snapshot()
        routine = self._acquisition.routine
        waiting_for_frames = snapshot.current in _WORKS_ON_FRAMES and not (
            # the darkfield's bundle fit: computation on the frames it has, on the acquisition's thread
            snapshot.current is S.calibrating and (routine is None or not routine.waits_for_frames)
        )
        if not waiting_for_frames:
            self._camera_watch.reset()
            return
        waited_s = t_s - max(self._acquisition.frame_received_s, snapshot.since_s)
        cause = self._camera_watch.check(waited_s, snapshot.current.value)
        if cause is not None:
            self._fault(cause)

    def _advance_programs(self, t_s: float, motion: MotionProgram) -> None:
        """Phase changes that follow from time: a move done, a scan done, a pulse over, an arming expired."""
        state = self._state
        current = state.current
        if current is S.laser_armed and not self._interlock.armed:
            state.request(C.disarm_laser, source="interlock", reason="arming expired or interlock tripped")
            return
        if current is S.firing and self._targeting.pulse_ended(t_s):
            state.complete(S.firing)
            return
        routine = self._acquisition.routine
        if current is S.homing and motion.done(t_s):
            self._motion.after_settle(t_s, lambda: state.complete(S.homing))
        elif current in (S.scanning, S.paused):
            self._scans.advance(t_s, motion)
        elif current is S.moving_to_target and motion.done(t_s):
            self._motion.after_settle(t_s, self._targeting.refine)
        elif current is S.calibrating and routine is not None:
            routine.advance(t_s, motion)
