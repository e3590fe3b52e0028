"""The instrument's real-time engine: one object that owns the devices and runs acquisition, mosaicking, the 1 kHz
control loop, visual servoing, scans, calibration and the laser, guarded by the instrument state machine.

Threads and time. The control loop runs at absolute 1 kHz deadlines (engine.control_timing.DeadlineLoop) and the
acquisition loop takes each camera frame through imaging, registration, the mosaic and the servo. Live (RealClock)
the set-point part of each tick runs in a process of its own (engine.control_process) when the analog outputs can be
handed over to it, as the simulated instrument's can: there no thread of the engine's process (acquisition, CAN,
console server) can hold up a tick, and a supervisor thread here does the rest of each tick's work from the records
it drains every millisecond or two. Otherwise the control thread sleeps coarsely and spins the last fraction of a
millisecond. Either way the loop sees the pipeline only through a few values (the servo's correction ramp, the newest
estimate), so a slow frame never delays a tick. On a VirtualClock, advance_to() interleaves the two
deterministically on the caller's thread, as fast as the CPU allows; the logic is the same code either way.

What the control loop does each tick: planned point of the current motion program (hold, move, scan) + the servo's
correction -> clamped to the linear workspace -> inverse kinematics -> volts (clamped) -> analog output; it reads the
encoders back, feeds the laser interlock, records a sample for the running scan, and publishes telemetry. Anything a
driver raises becomes a fault: motion holds, the laser disarms, the scan keeps what it has.

E-stop holds the tip where it was commanded at the next tick. It deliberately does not switch the motors off: the
tube is preloaded against the cams, so an unpowered axis would let it spring back across the tissue.

Frames. Scan plans and setpoints are in the drive frame; the mosaic is in the image frame, mapped to the drive frame
with the session's calibration (ImageToDrive: L, phi). The engine never reads simulation ground truth.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import tifffile

from drivers.interfaces import AnalogOut, Camera, HandoverAnalogOut, Laser, MotorAxes
from engine.bundle_calibration import BundleCalibration, calibrate_bundle
from engine.calibration_routines import BackgroundRoutine, CalibrationRoutine, PhiRoutine
from engine.clock import Clock, RealClock, VirtualClock
from engine.config import InstrumentConfig
from engine.control_process import ControlProcess, commanded_of, excess_of, planned_of
from engine.control_timing import DeadlineLoop, LoopTimingStats
from engine.events import EventCode, EventLog, scan_end_code
from engine.frame import Frame
from engine.imaging import ImagingPipeline
from engine.instrument_state import Command, Decision, InstrumentState, InstrumentStateMachine, Transition
from engine.kinematics import Kinematics
from engine.kinematics_tables import kinematics_tables
from engine.laser_interlock import LaserInterlock
from engine.motion import Hold, MotionProgram, MoveTo, ScanMotion
from engine.mosaicker import FrameEstimate, Mosaicker, MosaickerConfig
from engine.vision_process import ProcessMosaicker
from engine.probe_calibration import ProbeCalibration, find_probe_calibration, save_probe_calibration
from engine.publish import Topic
from engine.scan_record import ScanRecord, ScanStatus
from engine.servo import ImageToDrive, ServoConfig, VisualServo
from engine.setpoint import SetpointKernel
from engine.telemetry import (CalibrationStatus, EngineStatus, LoopCounters, MosaicUpdate, StateUpdate,
                              Telemetry)
from engine.trajectory import PlanError, ScanPlan, build_trajectory, check_workspace, plan_figures

log = logging.getLogger(__name__)

S = InstrumentState
C = Command


@dataclass
class EngineDevices:
    """The devices the engine drives, through their interfaces only."""

    analog_out: AnalogOut
    camera: Camera
    motors: MotorAxes
    laser: Laser


@dataclass(frozen=True)
class EngineSettings:
    """Operational choices of the engine that are not properties of the instrument."""

    approach_speed_um_s: float = 1000.0
    settle_s: float = 0.25
    background_frames: int = 16
    target_tolerance_um: float = 3.0
    target_iterations: int = 6
    telemetry_hz: float = 60.0
    readback_every_ticks: int = 5
    switch_interval_s: float = 0.0001
    spin_s: float = 0.0
    control_process: bool = True
    """Live, run the 1 kHz loop in a process of its own (engine.control_process) when the analog outputs can be
    handed over; otherwise on a thread of the engine's process."""
    control_process_spin_s: float = 0.0002
    """The control process spins this long before each deadline (it has a core's scheduler to itself, not a lock)."""
    control_stall_s: float = 0.05
    """No tick record from the control process for this long: it has stopped, and the engine faults."""
    samples_history: int = 400
    calibration_scan_um: float = 800.0
    calibration_max_residual_um: float = 15.0
    calibration_scan_speed_um_s: float = 1000.0
    calibration_repeats: int = 3


class Engine:
    """See the module docstring. Commands return a Decision (accepted, reason); none blocks on motion."""

    def __init__(self, config: InstrumentConfig, devices: EngineDevices, clock: Clock, *,
                 calibration_dir: Path | None = None, servo_config: ServoConfig | None = None,
                 mosaicker_config: MosaickerConfig | None = None, settings: EngineSettings | None = None) -> None:
        # One OpenCV thread: the pipeline then leaves the other core to the control loop, and results are the same
        # bit for bit from run to run (OpenCV's work split changes floating-point sums).
        cv2.setNumThreads(1)
        self.config = config
        self.devices = devices
        self.clock = clock
        self.settings = settings or EngineSettings()
        self.kinematics = Kinematics(config)
        self._forward_table = kinematics_tables(config)[1]
        self._setpoint_kernel = SetpointKernel(config)
        self.events = EventLog(clock)
        self.state = InstrumentStateMachine(clock, self.events)
        self.interlock = LaserInterlock(clock, config.laser, self.events)
        self._probe = config.active_probe
        self._frame_period_s = 1.0 / self._probe.fps
        self.servo = VisualServo(servo_config or ServoConfig(), clock, self._frame_period_s)
        self._mosaicker_config = mosaicker_config or MosaickerConfig()
        self._period_s = 1.0 / config.rates.daq_hz
        self._lock = threading.RLock()
        self._motion: MotionProgram = Hold(np.zeros(2))
        self._last_cmd_um = np.zeros(2)
        self._commanded: deque[tuple[float, float, float]] = deque(maxlen=self.settings.samples_history)
        self._measured_um = np.zeros(2)
        self._measured_t_s = 0.0
        self._pipeline: ImagingPipeline | None = None
        self._mosaicker: Mosaicker | ProcessMosaicker | None = None
        self._image_to_drive: ImageToDrive | None = None
        self.calibration: ProbeCalibration | None = None
        self.background: np.ndarray | None = None
        self._calibration_dir = calibration_dir
        self._cmd_at_last_frame_um: np.ndarray | None = None
        self._last_estimate: FrameEstimate | None = None
        self._last_estimate_drive_um: np.ndarray | None = None
        self._scan: ScanRecord | None = None
        self._scan_motion: ScanMotion | None = None
        self._scan_est_origin_um: np.ndarray | None = None
        self._phase_deadline_s: float | None = None
        self.scans: list[ScanRecord] = []
        self._target_image_um: np.ndarray | None = None
        self._target_iteration = 0
        self._fire_end_s: float | None = None
        self._routine: CalibrationRoutine | None = None
        self._frames_seen = 0
        self._frame_times: deque[float] = deque(maxlen=120)
        self._telemetry_every = max(1, round(config.rates.daq_hz / self.settings.telemetry_hz))
        virtual = isinstance(clock, VirtualClock)
        self.loop = DeadlineLoop(self._period_s, clock, self._virtual_tick if virtual else self._control_tick,
                                 spin_s=self.settings.spin_s, switch_interval_s=self.settings.switch_interval_s,
                                 on_failure=lambda error: self._fault(f"control loop: {error}"))
        self.telemetry = Topic[Telemetry]("telemetry")
        self.frames = Topic[Frame]("frames")
        self.mosaic_updates = Topic[MosaicUpdate]("mosaic")
        self.state_updates = Topic[StateUpdate]("state")
        self._acquisition_thread: threading.Thread | None = None
        self._control_process: ControlProcess | None = None
        self._supervisor_thread: threading.Thread | None = None
        self._running = threading.Event()
        self.acquisition_delays_s: deque[float] = deque(maxlen=5000)
        """Per servoed frame: from its acquisition (mid-exposure) to the correction computed from it."""
        self.pipeline_delays_s: deque[float] = deque(maxlen=5000)
        """Per servoed frame: from the camera delivering it to the correction (the console's own share)."""
        self._frame_received_s = 0.0
        self._wire_state_machine()
        if calibration_dir is not None:
            self._load_calibration(calibration_dir)

    # ----------------------------------------------------------------------------------------- state machine wiring

    def _wire_state_machine(self) -> None:
        state = self.state
        state.on_enter(S.estop, lambda tr: self._halt("e-stop", ScanStatus.aborted))
        state.on_enter(S.estop, lambda tr: self.interlock.estop())
        state.on_enter(S.fault, lambda tr: self._halt("fault", ScanStatus.faulted))
        state.on_enter(S.fault, lambda tr: self.interlock.fault(state.state_snapshot().get("fault_cause") or "fault"))
        state.on_exit(S.laser_armed, self._leave_armed)
        state.set_gate(C.start_scan, self._gate_scan)
        state.set_gate(C.move_to_target, self._gate_move_to_target)
        state.set_gate(C.arm_laser, self._gate_arm)
        state.set_gate(C.fire_laser, self._gate_fire)
        state.set_gate(C.connect, self._gate_connect)
        state.set_gate(C.power_on, self._gate_power_on)
        state.set_gate(C.reset, self._gate_reset)
        self.events.subscribe(lambda event: self.state_updates.publish(
            StateUpdate(event=event, state=self.state.state_snapshot())))

    def _leave_armed(self, transition: Transition) -> None:
        if transition.to_state is not S.firing:
            self.interlock.disarm(f"left laser_armed ({transition.trigger})")

    def _halt(self, why: str, scan_status: ScanStatus) -> None:
        """Entry action of estop and fault: hold still from the next tick on, end the scan keeping its results."""
        with self._lock:
            self._hold_here()
            self._routine = None
            self._fire_end_s = None
            scan = self._scan
            if scan is not None and not scan.finished:
                self._end_scan_locked(scan_status)
        log.warning("motion halted: %s", why)

    # --------------------------------------------------------------------------------------------------- running

    def start(self) -> None:
        """Run live on a real clock: the control thread and the acquisition thread."""
        if isinstance(self.clock, VirtualClock):
            raise RuntimeError("a VirtualClock engine is stepped with advance_to(), not started")
        self._running.set()
        analog_out = self.devices.analog_out
        if self.settings.control_process and isinstance(analog_out, HandoverAnalogOut) and isinstance(self.clock, RealClock):
            with self._lock:
                self._control_process = ControlProcess(
                    self.config, analog_out.hand_over(), self.clock, self._motion, self.servo.ramp,
                    spin_s=self.settings.control_process_spin_s)
                self.servo.on_ramp = self._control_process.publish_ramp
            self._supervisor_thread = threading.Thread(target=self._supervise_control_process,
                                                       name="endoscan-supervisor", daemon=True)
            self._supervisor_thread.start()
        else:
            self.loop.run_in_thread()
        self._acquisition_thread = threading.Thread(target=self._acquisition_loop, name="endoscan-acquisition",
                                                    daemon=True)
        self._acquisition_thread.start()

    def stop(self) -> None:
        self._running.clear()
        if self._supervisor_thread is not None:
            self._supervisor_thread.join(timeout=2.0)
            self._supervisor_thread = None
        if self._control_process is not None:
            self.servo.on_ramp = None
            self._control_process.close()
        self.loop.stop()
        if self._acquisition_thread is not None:
            self._acquisition_thread.join(timeout=2.0)
            self._acquisition_thread = None
        self._close_mosaicker()

    def _close_mosaicker(self) -> None:
        if isinstance(self._mosaicker, ProcessMosaicker):
            self._mosaicker.close()

    def advance_to(self, t_s: float) -> None:
        """VirtualClock: run every control tick and camera frame due up to t_s, in time order."""
        if not isinstance(self.clock, VirtualClock):
            raise RuntimeError("advance_to() needs a VirtualClock engine")
        self.loop.step_virtual(t_s)

    def advance(self, duration_s: float) -> None:
        self.advance_to(self.clock.now_s() + duration_s)

    def run_until(self, condition: Callable[[], bool], timeout_s: float, step_s: float = 0.05) -> bool:
        """VirtualClock: advance until condition() holds (True) or timeout_s of instrument time passes (False)."""
        deadline = self.clock.now_s() + timeout_s
        while self.clock.now_s() < deadline:
            if condition():
                return True
            self.advance(step_s)
        return condition()

    def _virtual_tick(self, tick: int, t_s: float) -> None:
        """On a VirtualClock the acquisition shares the tick: the camera is polled right after each control tick."""
        self._control_tick(tick, t_s)
        self._poll_camera()

    def _acquisition_loop(self) -> None:
        while self._running.is_set():
            if not self._poll_camera():
                time.sleep(0.0005)

    def _poll_camera(self) -> bool:
        try:
            frame = self.devices.camera.grab(self.clock.now_s())
        except Exception as error:  # a driver failure of any kind is a fault, never a crash of the loop
            self._fault(f"camera: {error}")
            return False
        if frame is None:
            return False
        self._frame_received_s = self.clock.now_s()
        try:
            self._on_frame(frame)
        except Exception as error:  # the pipeline must never die silently: the instrument stops, with the cause
            log.exception("frame %d could not be processed", frame.seq)
            self._fault(f"image pipeline: {error}")
        return True

    # ---------------------------------------------------------------------------------------------- control loop

    def _control_tick(self, tick: int, t_s: float) -> None:
        """One tick run by the engine itself: the set-point out, then the rest of the tick's work."""
        with self._lock:
            motion = self._motion
            servo_on = self._servo_applies_to(motion)
        planned = motion.setpoint_um(t_s)
        setpoint = self._setpoint_kernel.setpoint(planned, self.servo.correction_at(t_s) if servo_on else np.zeros(2))
        try:
            self.devices.analog_out.write_v(setpoint.v1_v, setpoint.v2_v, t_s)
        except Exception as error:
            self._fault(f"motion drivers: {error}")
            return
        self._after_setpoint(tick, t_s, motion, planned, setpoint.commanded_um, setpoint.excess_um)

    def _servo_applies_to(self, motion: MotionProgram) -> bool:
        """The servo's correction is added while the scan's own motion plays (not while approaching or holding)."""
        return self._scan is not None and not self._scan.finished and motion is self._scan_motion

    def _supervise_control_process(self) -> None:
        """Live with the loop in its own process: each tick's record handled at its deadline, a failed or stalled
        loop a fault."""
        process = self._control_process
        last_record_s = self.clock.now_s()
        faulted = False
        while self._running.is_set():
            rows = process.drain()
            now_s = self.clock.now_s()
            if len(rows):
                last_record_s = now_s
            for row in rows:
                with self._lock:
                    motion = self._motion  # per tick, as the inline tick reads it: a tick may change it
                self._after_setpoint(int(row[0]), float(row[1]), motion, planned_of(row), commanded_of(row),
                                     excess_of(row))
            if not faulted and process.failure is not None:
                faulted = True
                self._fault(f"control loop: {process.failure}")
            elif not faulted and now_s - last_record_s > self.settings.control_stall_s:
                faulted = True
                self._fault(f"control loop: no tick for {1e3 * (now_s - last_record_s):.0f} ms")
            time.sleep(0.001)

    def _after_setpoint(self, tick: int, t_s: float, motion: MotionProgram, planned: np.ndarray,
                        commanded: np.ndarray, excess: np.ndarray) -> None:
        """The rest of tick `tick` (deadline t_s) once its set-point is out: readback, records, laser interlock,
        phase changes, telemetry."""
        if excess[0] != 0.0 or excess[1] != 0.0:
            self.servo.notify_clamped(excess)
        try:
            if tick % self.settings.readback_every_ticks == 0:
                self._measured_um = np.array(self._forward_table.tip_um(*self.devices.motors.measured_deg()))
                self._measured_t_s = t_s
            measured = self._measured_um
        except Exception as error:
            self._fault(f"motion drivers: {error}")
            return
        with self._lock:
            self._last_cmd_um = commanded.copy()
            self._commanded.append((t_s, float(commanded[0]), float(commanded[1])))
            scan = self._scan
            if scan is not None and scan.status is ScanStatus.running:
                est = self._last_estimate_drive_um
                ex, ey = (float(est[0]), float(est[1])) if est is not None else (math.nan, math.nan)
                scan.samples.append((t_s, float(planned[0]), float(planned[1]), float(commanded[0]),
                                     float(commanded[1]), ex, ey, float(measured[0]), float(measured[1])))
        try:
            enable_ok = bool(self.devices.laser.interlock_ok())
        except Exception as error:
            self._fault(f"laser: {error}")
            return
        # Fed every tick, not only when arming is asked for, so the interlock's arm_refusal() (which the operator's
        # display and the aiming procedure wait on) reflects the hardware enable input as it is now.
        self.interlock.hardware_enable_ok = enable_ok
        self.interlock.update_position(measured, self._measured_t_s)
        self.interlock.tick(t_s)
        self._advance_programs(t_s, motion)
        if tick % self._telemetry_every == 0:
            self.telemetry.publish(self._telemetry(t_s, planned, commanded, measured))

    def _advance_programs(self, t_s: float, motion: MotionProgram) -> None:
        """Phase changes that follow from time: a move done, a scan done, a pulse over, an arming expired."""
        current = self.state.current
        if current is S.laser_armed and not self.interlock.armed:
            self.state.request(C.disarm_laser, source="interlock", reason="arming expired or interlock tripped")
            return
        if current is S.firing and self._fire_end_s is not None and t_s >= self._fire_end_s:
            self._fire_end_s = None
            self.state.complete(S.firing)
            return
        if current is S.homing and motion.done(t_s):
            self._after_settle(t_s, lambda: self.state.complete(S.homing))
        elif current in (S.scanning, S.paused):
            self._advance_scan(t_s, motion)
        elif current is S.moving_to_target and motion.done(t_s):
            self._after_settle(t_s, self._refine_target)
        elif current is S.calibrating and self._routine is not None:
            self._routine.advance(t_s, motion)

    def _after_settle(self, t_s: float, then: Callable[[], None]) -> None:
        if self._phase_deadline_s is None:
            self._phase_deadline_s = t_s + self.settings.settle_s
        elif t_s >= self._phase_deadline_s:
            self._phase_deadline_s = None
            then()

    def _telemetry(self, t_s: float, planned: np.ndarray, commanded: np.ndarray, measured: np.ndarray) -> Telemetry:
        estimate = self._last_estimate
        est_drive = self._last_estimate_drive_um
        status = self.servo.status
        frame_rate = 0.0
        if len(self._frame_times) >= 2:
            span = self._frame_times[-1] - self._frame_times[0]
            frame_rate = (len(self._frame_times) - 1) / span if span > 0 else 0.0
        return Telemetry(
            t_s=t_s, state=self.state.current.value, desired=self.state.desired.value,
            planned_um=_pair(planned), commanded_um=_pair(commanded), measured_um=_pair(measured),
            estimated_um=None if est_drive is None else _pair(est_drive),
            servo_error_um=status.error_um, servo_correction_um=status.correction_um,
            registration_quality=None if estimate is None else estimate.quality,
            registration_accepted=None if estimate is None else estimate.accepted,
            # Counters only: the percentiles (a sort over the stats window) are computed on the reader's thread by
            # status(), never in the control loop.
            frame_rate_hz=frame_rate,
            loop=LoopCounters(ticks_run=self.loop_stats.ticks_run, ticks_missed=self.loop_stats.ticks_missed),
            scan_id=None if self._scan is None else self._scan.scan_id,
            laser=self.interlock.snapshot(t_s),
        )

    # ------------------------------------------------------------------------------------------------ acquisition

    def _on_frame(self, frame: Frame) -> None:
        self._frames_seen += 1
        self._frame_times.append(frame.t_acq_s)
        self.frames.publish(frame)
        routine = self._routine
        if routine is not None and routine.wants_frames:
            routine.on_frame(frame)
            return
        mosaicker = self._mosaicker
        if mosaicker is None:
            return
        commanded_now = self._commanded_at(frame.t_acq_s)
        commanded_shift = None
        if self._image_to_drive is not None and self._cmd_at_last_frame_um is not None and commanded_now is not None:
            commanded_shift = tuple(self._image_to_drive.to_image(commanded_now - self._cmd_at_last_frame_um))
        self._cmd_at_last_frame_um = commanded_now
        scan = self._scan
        inserting = scan is not None and scan.status is ScanStatus.running
        estimate = mosaicker.add(frame, commanded_shift, insert=inserting, defer_insert=True)
        to_drive = self._image_to_drive or ImageToDrive(1.0, 0.0)
        est_drive = to_drive.to_drive(estimate.position_um)
        with self._lock:
            self._last_estimate = estimate
            self._last_estimate_drive_um = est_drive
        if routine is not None:
            routine.on_estimate(frame, estimate, commanded_now)
        if inserting and scan is not None:
            self._servo_frame(scan, frame, estimate, est_drive)
            now_s = self.clock.now_s()
            self.acquisition_delays_s.append(now_s - frame.t_acq_s)
            self.pipeline_delays_s.append(now_s - self._frame_received_s)
        mosaicker.finish_insert()  # after the servo: the correction does not wait for the mosaic
        if inserting and scan is not None and estimate.accepted:
            self.mosaic_updates.publish(MosaicUpdate(scan_id=scan.scan_id, seq=frame.seq, t_acq_s=frame.t_acq_s))
        if estimate.tracking_lost and self.state.current in (S.scanning, S.moving_to_target, S.laser_armed):
            self._fault(f"registration lost for more than {self._mosaicker_config.max_bridge_frames} frames")

    def _servo_frame(self, scan: ScanRecord, frame: Frame, estimate: FrameEstimate, est_drive: np.ndarray) -> None:
        scan.estimates.append(estimate)
        scan_motion = self._scan_motion
        if scan_motion is None:
            return
        if self._scan_est_origin_um is None:
            if not estimate.accepted:
                return
            self._scan_est_origin_um = est_drive.copy()
        scan_t_s = scan_motion.scan_time_s(frame.t_acq_s)
        planned = scan_motion.planned_at_scan_time(scan_t_s) - scan_motion.trajectory.xy_um[0]
        relative = est_drive - self._scan_est_origin_um
        if scan.plan.servo and self._image_to_drive is not None and not scan_motion.paused:
            self.servo.update(frame.t_acq_s, relative, planned, valid=estimate.accepted)

    def _commanded_at(self, t_s: float) -> np.ndarray | None:
        with self._lock:
            history = list(self._commanded)
        if not history:
            return None
        times = np.array([h[0] for h in history])
        index = int(np.clip(np.searchsorted(times, t_s), 0, len(history) - 1))
        return np.array(history[index][1:])

    # ------------------------------------------------------------------------------------------------- commands

    def _decide(self, command: Command, source: str, **details: Any) -> Decision:
        return self.state.request(command, source=source, **details)

    def _refuse(self, command: Command, source: str, reason: str) -> Decision:
        """A refusal decided before the state machine (an invalid argument): logged like any refusal."""
        current = self.state.current
        self.events.append(EventCode.command_refused, f"{command.value} refused in {current.value}: {reason}",
                           command=command.value, source=source, reason=reason)
        return Decision(False, reason, current, current, self.state.desired)

    def connect(self, source: str = "local") -> Decision:
        return self._decide(C.connect, source)

    def disconnect(self, source: str = "local") -> Decision:
        return self._decide(C.disconnect, source)

    def power_on(self, source: str = "local") -> Decision:
        """Enable the motors and home: the tip moves to the workspace centre, then the state is ready.

        The motor controllers are enabled first (refused, naming the controller, if they cannot be)."""
        decision = self._decide(C.power_on, source)
        if decision.accepted:
            self._start_move(np.zeros(2))
        return decision

    def home(self, source: str = "local") -> Decision:
        """Move the tip back to the workspace centre; the enabled controllers follow their analog set-values (the
        encoders' zero is the mechanism's rest position, set at connect)."""
        decision = self._decide(C.home, source)
        if decision.accepted:
            self._start_move(np.zeros(2))
        return decision

    def power_off(self, source: str = "local") -> Decision:
        """Hold still and switch the motor controllers' power stages off; if they do not confirm, fault."""
        decision = self._decide(C.power_off, source)
        if decision.accepted:
            self._halt("power off", ScanStatus.aborted)
            failure = self._motor_command("power off", self.devices.motors.power_off)
            if failure is not None:
                self._fault(failure)
        return decision

    def estop(self, source: str = "local") -> Decision:
        return self._decide(C.estop, source)

    def reset(self, source: str = "local") -> Decision:
        """Leave fault or e-stop for idle: the controllers' faults are reset and their power stages left off."""
        decision = self._decide(C.reset, source)
        if decision.accepted:
            self.interlock.reset()
        return decision

    # ---- motor controllers: commanded from the command's thread, never from the control loop (CAN round trips)

    def _gate_connect(self) -> str | None:
        """The drives are off, so the preloaded tube rests at the mechanism's centre: that is the encoders' zero."""
        return self._motor_command("zeroing the encoders", self.devices.motors.home)

    def _gate_power_on(self) -> str | None:
        failure = self._motor_command("power on", self.devices.motors.power_on)
        if failure is not None:
            self._motor_command("power off", self.devices.motors.power_off)  # a drive that did come on goes off
        return failure

    def _gate_reset(self) -> str | None:
        return (self._motor_command("fault reset", self.devices.motors.reset_fault)
                or self._motor_command("power off", self.devices.motors.power_off))

    def _motor_command(self, what: str, command: Callable[[], None]) -> str | None:
        """Run one motor-controller command; None, or the failure as a refusal or fault cause naming it."""
        try:
            command()
        except Exception as error:  # any driver failure, named; never an exception out of a command
            log.warning("motors: %s failed: %s", what, error)
            return f"motors: {what} failed: {error}"
        return None

    def _set_motion(self, program: MotionProgram) -> None:
        """Make program the current motion (or tell the loop a paused or resumed scan changed); under self._lock."""
        self._motion = program
        if self._control_process is not None:
            self._control_process.send_program(program, self._servo_applies_to(program))

    def _hold_here(self) -> None:
        """Hold where the tip is commanded at the next tick (e-stop, fault, abort, a scan's end); under self._lock."""
        self._motion = Hold(self._last_cmd_um.copy())
        if self._control_process is not None:
            self._control_process.hold_here()

    def _fault(self, cause: str) -> None:
        log.error("fault: %s", cause)
        self.state.enter_fault(cause)

    def _start_move(self, goal_um: np.ndarray, speed_um_s: float | None = None) -> None:
        with self._lock:
            self._phase_deadline_s = None
            self._set_motion(MoveTo(self._last_cmd_um.copy(), np.asarray(goal_um, dtype=float), self.clock.now_s(),
                                    speed_um_s or self.settings.approach_speed_um_s))

    def move_by(self, offset_um: np.ndarray, speed_um_s: float) -> np.ndarray:
        """For calibration routines: move the tip by offset_um from where it is commanded; returns the start."""
        start = self.commanded_um
        self._start_move(start + np.asarray(offset_um, dtype=float), speed_um_s)
        return start

    @property
    def bundle_calibration(self) -> BundleCalibration | None:
        return None if self._pipeline is None else self._pipeline.calibration

    # ---- calibration

    def capture_background(self, source: str = "local") -> Decision:
        """Average darkfield frames (the operator holds the probe off the tissue) and calibrate the bundle on them."""
        return self._start_routine(BackgroundRoutine(self), source)

    def calibrate_phi(self, source: str = "local") -> Decision:
        """Repeated linear x scans; fit the rotation phi (and report the scale) between mosaic and drive axes."""
        if self._pipeline is None:
            return self._refuse(C.calibrate, source, "capture the darkfield background first")
        return self._start_routine(PhiRoutine(self), source)

    def _start_routine(self, routine: CalibrationRoutine, source: str) -> Decision:
        decision = self._decide(C.calibrate, source, routine=routine.name)
        if decision.accepted:
            with self._lock:
                self._routine = routine
            routine.begin(self.clock.now_s())
        return decision

    def finish_routine(self, ok: bool, code: EventCode, message: str, **details: Any) -> None:
        """A calibration routine's end: logged, saved when it succeeded, and the state leaves calibrating."""
        with self._lock:
            self._routine = None
        self.events.append(code, message, **details)
        if ok:
            self._save_calibration()
            self.state.complete(S.calibrating)
        else:
            self.state.request(C.abort_scan, source="engine", reason=message)

    def install_pipeline(self, background: np.ndarray) -> None:
        """Calibrate the bundle on a darkfield background and start tracking with a fresh mosaicker."""
        bundle = calibrate_bundle(background)
        self.background = background
        self._pipeline = ImagingPipeline(bundle, background=background)
        self._close_mosaicker()
        if isinstance(self.clock, VirtualClock):
            self._mosaicker = Mosaicker(self._pipeline, self._probe.um_per_camera_px, self._mosaicker_config)
        else:
            self._mosaicker = ProcessMosaicker(self._pipeline, background, self._probe.um_per_camera_px,
                                               self._mosaicker_config)
        self._cmd_at_last_frame_um = None

    def install_calibration(self, calibration: ProbeCalibration) -> None:
        self.calibration = calibration
        self._image_to_drive = ImageToDrive(calibration.scale, math.radians(calibration.phi_deg))

    def _load_calibration(self, directory: Path) -> None:
        """At start-up: the newest calibration of this probe in the directory, with its background, if there is one."""
        if not directory.is_dir() or not any(directory.glob(f"{self.config.probe}_*.json")):
            return
        calibration = find_probe_calibration(directory, self.config.probe)
        self.install_calibration(calibration)
        details: dict[str, Any] = {"phi_deg": calibration.phi_deg, "created_utc": calibration.created_utc.isoformat()}
        if calibration.background_file is not None:
            background_path = directory / calibration.background_file
            self.install_pipeline(tifffile.imread(background_path))
            details["background_file"] = calibration.background_file
        self.events.append(EventCode.calibration_loaded, f"calibration of {calibration.created_utc:%Y-%m-%d %H:%M} UTC "
                                                         f"loaded", **details)

    def _save_calibration(self) -> None:
        """Persist phi, the bundle and the background (when both are known) so the next start-up loads them."""
        directory = self._calibration_dir
        if directory is None or self.calibration is None:
            return
        directory.mkdir(parents=True, exist_ok=True)
        created = datetime.now(timezone.utc)
        background_file = None
        if self.background is not None:
            background_file = f"{self.config.probe}_{created:%Y%m%dT%H%M%SZ}_background.tif"
            tifffile.imwrite(directory / background_file, self.background, photometric="minisblack")
        calibration = replace(self.calibration, created_utc=created, background_file=background_file,
                              bundle=None if self._pipeline is None else self._pipeline.calibration)
        path = save_probe_calibration(calibration, directory)
        self.calibration = calibration
        self.events.append(EventCode.calibration_saved, f"calibration saved to {path.name}", file=str(path))

    # ---- scans

    def validate_plan(self, plan: ScanPlan) -> dict:
        """Dry-run a plan: its figures, or PlanError naming the field or the first point outside the workspace."""
        trajectory = build_trajectory(plan, self.config)
        check_workspace(trajectory, self.config.workspace)
        return plan_figures(trajectory, self._probe).to_dict()

    def _gate_scan(self) -> str | None:
        if self._pipeline is None:
            return "capture the darkfield background first"
        if self._image_to_drive is None:
            return "calibrate phi first"
        return None

    def start_scan(self, plan: ScanPlan, source: str = "local") -> tuple[Decision, ScanRecord | None]:
        """Validate and start a scan: approach its start point, settle, then scan; the mosaic starts fresh."""
        try:
            trajectory = build_trajectory(plan, self.config)
            check_workspace(trajectory, self.config.workspace)
        except PlanError as error:
            return self._refuse(C.start_scan, source, f"invalid plan: {error}"), None
        decision = self._decide(C.start_scan, source, pattern=plan.pattern.value)
        if not decision.accepted:
            return decision, None
        with self._lock:
            # The gate refused the scan without a pipeline, and install_pipeline sets pipeline and mosaicker together.
            mosaic = self._mosaicker.new_mosaic()
            record = ScanRecord(plan=trajectory.plan, figures=plan_figures(trajectory, self._probe), mosaic=mosaic)
            self._scan = record
            self.scans.append(record)
            self._scan_motion = ScanMotion(trajectory, t_start_s=math.inf)
            self._scan_est_origin_um = None
            self._phase_deadline_s = None
            self._set_motion(MoveTo(self._last_cmd_um.copy(), trajectory.xy_um[0].copy(), self.clock.now_s(),
                                    self.settings.approach_speed_um_s))
            self.servo.set_enabled(plan.servo)
            self.interlock.scanning = True
        self.events.append(EventCode.scan_started, f"scan {record.scan_id} started ({plan.pattern.value})",
                           scan_id=record.scan_id, plan=plan.model_dump(mode="json"))
        return decision, record

    def _advance_scan(self, t_s: float, motion: MotionProgram) -> None:
        scan, scan_motion = self._scan, self._scan_motion
        if scan is None or scan_motion is None or scan.finished:
            return
        if scan.status is ScanStatus.approaching and motion.done(t_s):
            self._after_settle(t_s, lambda: self._begin_scanning(t_s))
        elif scan.status is ScanStatus.running and scan_motion.done(t_s):
            with self._lock:
                self._end_scan_locked(ScanStatus.completed)
            self.state.complete(S.scanning)

    def _begin_scanning(self, t_s: float) -> None:
        with self._lock:
            scan, old = self._scan, self._scan_motion
            if scan is None or old is None:
                return
            self.servo.reset()
            self._scan_motion = ScanMotion(old.trajectory, t_start_s=t_s)
            self._set_motion(self._scan_motion)
            scan.status = ScanStatus.running
            scan.t_started_s = t_s
            scan.origin_drive_um = _pair(self._last_cmd_um)

    def _end_scan_locked(self, status: ScanStatus) -> None:
        scan = self._scan
        if scan is None:
            return
        scan.status = status
        scan.t_ended_s = self.clock.now_s()
        self._hold_here()
        self.interlock.scanning = False
        self.events.append(scan_end_code(status.value), f"scan {scan.scan_id} {status.value}", scan_id=scan.scan_id,
                           status=status.value, frames=len(scan.estimates))

    def pause(self, source: str = "local") -> Decision:
        scan_motion = self._scan_motion
        if self._scan is not None and self._scan.status is ScanStatus.approaching:
            return self._refuse(C.pause, source, "the probe is still approaching the scan's start point")
        decision = self._decide(C.pause, source)
        if decision.accepted and scan_motion is not None:
            with self._lock:
                scan_motion.pause(self.clock.now_s())
                self._set_motion(self._motion)
                if self._scan is not None:
                    self._scan.status = ScanStatus.paused
        return decision

    def resume(self, source: str = "local") -> Decision:
        decision = self._decide(C.resume, source)
        if decision.accepted and self._scan_motion is not None:
            with self._lock:
                self._scan_motion.resume(self.clock.now_s())
                self._set_motion(self._motion)
                if self._scan is not None:
                    self._scan.status = ScanStatus.running
        return decision

    def stop_scan(self, source: str = "local") -> Decision:
        """End the scan cleanly where it is; its mosaic and records are kept (status stopped)."""
        decision = self._decide(C.stop_scan, source)
        if decision.accepted:
            with self._lock:
                self._end_scan_locked(ScanStatus.stopped)
        return decision

    def abort_scan(self, source: str = "local") -> Decision:
        """Abandon the scan (or calibration, or move): motion holds at once; what was recorded is kept, as aborted."""
        decision = self._decide(C.abort_scan, source)
        if decision.accepted:
            with self._lock:
                self._routine = None
                if self._scan is not None and not self._scan.finished:
                    self._end_scan_locked(ScanStatus.aborted)
                self._hold_here()
        return decision

    @property
    def current_scan(self) -> ScanRecord | None:
        return self._scan

    # ---- laser

    def set_target(self, x_um: float, y_um: float, source: str = "local") -> Decision:
        """Aim the laser at a point of the mosaic (mosaic frame, um)."""
        if not (math.isfinite(x_um) and math.isfinite(y_um)):
            return self._refuse(C.set_target, source, "target coordinates must be finite numbers")
        if self._mosaicker is None:
            return self._refuse(C.set_target, source, "there is no mosaic to aim on: capture the background and scan")
        decision = self._decide(C.set_target, source, target_um=[x_um, y_um])
        if decision.accepted:
            with self._lock:
                self._target_image_um = np.array([x_um, y_um], dtype=float)
            self.interlock.set_target(None)
        return decision

    def _gate_move_to_target(self) -> str | None:
        if self._target_image_um is None:
            return "set a target on the mosaic first"
        if self._mosaicker is None or self._image_to_drive is None or self._last_estimate is None:
            return "the probe's position on the mosaic is not known"
        return None

    def move_to_target(self, source: str = "local") -> Decision:
        """Bring the laser fibre over the target: move by the visual error, settle, re-measure, repeat."""
        decision = self._decide(C.move_to_target, source)
        if decision.accepted:
            self._target_iteration = 0
            self.interlock.moving = True
            self._move_by_visual_error()
        return decision

    def _visual_target_error_drive_um(self) -> np.ndarray:
        """Drive-frame displacement that would put the probe at the aim point, from the newest estimate (the
        move_to_target gate has made sure all three are known)."""
        if self._image_to_drive is None or self._target_image_um is None or self._last_estimate is None:
            raise RuntimeError("laser aiming needs a calibration, a target and a position estimate")
        laser = self.config.laser
        offset_image = self._image_to_drive.to_image(np.array([laser.offset_x_um, laser.offset_y_um]))
        aim_image = self._target_image_um - offset_image
        return self._image_to_drive.to_drive(aim_image - np.asarray(self._last_estimate.position_um))

    def _move_by_visual_error(self) -> None:
        error = self._visual_target_error_drive_um()
        self._start_move(self._last_cmd_um + error)

    def _refine_target(self) -> None:
        error = self._visual_target_error_drive_um()
        if float(np.hypot(*error)) <= self.settings.target_tolerance_um:
            laser = self.config.laser
            self.interlock.moving = False
            self.interlock.set_target(self._last_cmd_um + np.array([laser.offset_x_um, laser.offset_y_um]))
            self.events.append(EventCode.laser_aimed, "laser aimed at the target",
                               target_um=_pair(self._target_image_um), residual_um=float(np.hypot(*error)),
                               iterations=self._target_iteration + 1)
            self.state.complete(S.moving_to_target)
            return
        self._target_iteration += 1
        if self._target_iteration >= self.settings.target_iterations:
            self.interlock.moving = False
            self._fault(f"laser target not reached after {self._target_iteration} moves "
                        f"(residual {float(np.hypot(*error)):.1f} um)")
            return
        self._start_move(self._last_cmd_um + error)

    def _gate_arm(self) -> str | None:
        self.interlock.hardware_enable_ok = bool(self.devices.laser.interlock_ok())
        decision = self.interlock.arm(self.clock.now_s())
        return None if decision.accepted else decision.reason

    def arm_laser(self, source: str = "local") -> Decision:
        return self._decide(C.arm_laser, source)

    def disarm_laser(self, source: str = "local") -> Decision:
        return self._decide(C.disarm_laser, source)

    def _gate_fire(self) -> str | None:
        decision = self.interlock.fire(self.clock.now_s())
        return None if decision.accepted else decision.reason

    def fire_laser(self, source: str = "local") -> Decision:
        """One super pulse where the fibre points; the state reads firing for the pulse, then ready."""
        decision = self._decide(C.fire_laser, source)
        if not decision.accepted:
            return decision
        now = self.clock.now_s()
        try:
            self.devices.laser.fire(now)
        except Exception as error:
            self._fault(f"laser: {error}")
            return decision
        laser = self.config.laser
        self._fire_end_s = now + laser.pulse_ms / 1000.0
        self.events.append(EventCode.laser_pulse, "laser pulse delivered", power_w=laser.power_w,
                           pulse_ms=laser.pulse_ms,
                           target_um=None if self._target_image_um is None else _pair(self._target_image_um),
                           probe_drive_um=_pair(self._last_cmd_um))
        return decision

    # ---- read-outs

    @property
    def estimate(self) -> FrameEstimate | None:
        return self._last_estimate

    @property
    def loop_stats(self) -> LoopTimingStats:
        """The 1 kHz loop's timing, wherever it runs."""
        return self.loop.stats if self._control_process is None else self._control_process.stats

    @property
    def loop_scheduler(self) -> str:
        """How the 1 kHz loop is scheduled, and where."""
        return self.loop.scheduler if self._control_process is None else self._control_process.scheduler

    @property
    def commanded_um(self) -> np.ndarray:
        return self._last_cmd_um.copy()

    @property
    def frames_seen(self) -> int:
        return self._frames_seen

    def status(self) -> EngineStatus:
        return EngineStatus(
            state=self.state.state_snapshot(),
            calibrated=CalibrationStatus(background=self._pipeline is not None, phi=self._image_to_drive is not None,
                                         phi_deg=None if self.calibration is None else self.calibration.phi_deg),
            loop=self.loop_stats.snapshot(),
            laser=self.interlock.snapshot(self.clock.now_s()),
            scan=None if self._scan is None else self._scan.summary(),
        )


def _pair(vector: Any) -> tuple[float, float]:
    return float(vector[0]), float(vector[1])
