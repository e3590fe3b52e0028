"""The instrument's real-time engine: the command facade over the instrument state machine, and the parts that do
the work, each in a module of its own.

  engine.motion_control     the motion in force and where the tip is commanded (every job moves the tip through it)
  engine.control_tick       each 1 kHz tick: set-point, readback, scan samples, laser interlock, phases, telemetry
  engine.acquisition        each camera frame through the pipeline and the mosaicker to the scan and the servo
  engine.scan_controller    a scan's life: approach, settle, scan, pause and resume, end; the session's scans
  engine.targeting          laser aiming by the visual error, arming and firing
  engine.motor_commands     the motor controllers' own commands (zero, power on and off, fault reset)
  engine.calibration_store  calibration files: the newest loaded at start-up, a new one saved
  engine.deadlines          the deadline of every motion and routine in progress, checked by the control tick
  engine.runner             where the loops run, chosen once: inline on a VirtualClock; threads and the control
                            loop's own process live
  engine.telemetry          the telemetry, status and state-update messages

This module is over 400 lines because it is the whole command set in one place: one short method per command and
read-out the console, the server and the calibration routines use (about 45), each checking with the state machine
and handing the work to a part.

Threads and time. The control loop runs at absolute 1 kHz deadlines (engine.control_timing.DeadlineLoop) and the
acquisition takes each camera frame through imaging, registration, the mosaic and the servo. The loop sees the
pipeline only through a few values (the servo's correction ramp, the newest estimate), so a slow frame never delays a
tick. Live, the set-point part of each tick runs in a process of its own when it can (engine.runner); on a
VirtualClock, advance_to() interleaves ticks and frames deterministically on the caller's thread, as fast as the CPU
allows; the logic is the same code either way.

Shared state. One lock, an RLock the engine creates and MotionControl holds (`lock`), guards every field that the
control tick, the acquisition and the commands share; each part's docstring says which of its fields those are. A
field is written by the part that owns it (or, for the calibration routine and the installed pipeline, by the
engine's commands through the acquisition); the other parts only read it.

E-stop holds the tip where it was commanded at the next tick. It deliberately does not switch the motors off: the
tube is preloaded against the cams, so an unpowered axis would let it spring back across the tissue. Anything a
driver raises becomes a fault: motion holds, the laser disarms, the scan keeps what it has. E-stop and fault both
drop the laser's trigger at once and latch the laser off (Laser.shut_off) until reset re-arms it; every control tick
feeds the laser's hardware watchdog, so an engine that stops ticking leaves the laser latched off by its hardware.

Frames. Scan plans and setpoints are in the drive frame; the mosaic is in the image frame, mapped to the drive frame
with the session's calibration (ImageToDrive: L, phi). The engine never reads simulation ground truth.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np

from engine.acquisition import Acquisition
from engine.bundle_calibration import BundleCalibration, calibrate_bundle
from engine.calibration_routines import BackgroundRoutine, CalibrationRoutine, PhiRoutine
from engine.calibration_store import CalibrationStore
from engine.camera_watch import CameraWatch
from engine.clock import Clock
from engine.config import InstrumentConfig
from engine.control_tick import ControlTick
from engine.control_timing import LoopTimingStats
from engine.deadlines import DeadlineSlot, DeadlineWatch
from engine.engine_devices import EngineDevices
from engine.engine_settings import EngineSettings
from engine.events import EventCode, EventLog
from engine.imaging import ImagingPipeline
from engine.instrument_state import (
    COMPLETES_TO,
    Command,
    Decision,
    InstrumentState,
    InstrumentStateMachine,
    Transition,
)
from engine.json_types import JsonDict, JsonValue
from engine.kinematics import Kinematics
from engine.kinematics_tables import kinematics_tables
from engine.laser_interlock import LaserInterlock
from engine.mosaic import Mosaic
from engine.mosaicker import FrameEstimate, Mosaicker, MosaickerConfig
from engine.motion_control import MotionControl
from engine.motor_commands import MotorCommands
from engine.ports import Frame
from engine.position_filter import PositionFilterConfig
from engine.probe_calibration import ProbeCalibration
from engine.publish import Topic
from engine.readouts import engine_status, state_update
from engine.runner import runner_for
from engine.scan_controller import ScanController
from engine.scan_record import ScanRecord, ScanStatus
from engine.servo import ImageToDrive, ServoConfig, VisualServo
from engine.targeting import Targeting
from engine.telemetry import EngineStatus, MosaicUpdate, StateUpdate, Telemetry
from engine.trajectory import PlanError, PlanFigures, ScanPlan

log = logging.getLogger(__name__)

S = InstrumentState
C = Command


class Engine:
    """See the module docstring. Commands return a Decision (accepted, reason); none blocks on motion.

    The engine owns the instrument-wide objects (the state machine, the event log, the laser interlock, the servo,
    the topics its consumers subscribe to) and the installed calibration record and darkfield background; the work
    is done by its parts (engine.motion_control, engine.scan_controller, engine.targeting, engine.acquisition,
    engine.control_tick), run by a runner (engine.runner)."""

    def __init__(
        self,
        config: InstrumentConfig,
        devices: EngineDevices,
        clock: Clock,
        *,
        calibration_dir: Path | None = None,
        servo_config: ServoConfig | None = None,
        mosaicker_config: MosaickerConfig | None = None,
        position_filter_config: PositionFilterConfig | None = None,
        settings: EngineSettings | None = None,
    ) -> None:
        self.config = config
        self.devices = devices
        self.clock = clock
        self.settings = settings = settings or EngineSettings()
        self.kinematics = Kinematics(config)
        self._forward_table = kinematics_tables(config)[1]
        self.events = EventLog(clock)
        self.state = InstrumentStateMachine(clock, self.events)
        self.interlock = LaserInterlock(clock, config.laser, self.events)
        self._probe = config.active_probe
        self.servo = VisualServo(servo_config or ServoConfig(), clock, 1.0 / self._probe.fps)
        # Before phi is calibrated the engine's commands cannot be given to the mosaicker in its frame (the phi
        # calibration's own lines move the probe without them). The fixed-pattern estimate from the frames stays off
        # live until it is shown to keep the laser's aim (the console's aim-fire-rescan test missed its mark once with
        # it on); a flat field or the registration's zero-shift rejection removes the pattern live.
        self._mosaicker_config = mosaicker_config or MosaickerConfig(
            commands_may_be_untold=True, fixed_pattern_min_views=None
        )
        self.calibration: ProbeCalibration | None = None
        self.background: np.ndarray | None = None
        self.telemetry = Topic[Telemetry]("telemetry")
        self.frames = Topic[Frame]("frames")
        self.mosaic_updates = Topic[MosaicUpdate]("mosaic")
        self.state_updates = Topic[StateUpdate]("state")
        self._motors = MotorCommands(devices)
        self._lock = threading.RLock()
        self.deadlines = DeadlineWatch(
            settings.deadline_planned_factor, settings.deadline_allowance_s, settings.deadline_grace_s, self.events
        )
        self._motion = MotionControl(
            self._lock,
            clock,
            settings.approach_speed_um_s,
            settings.settle_s,
            settings.arrival_tolerance_um,
            settings.samples_history,
        )
        self._scans = ScanController(
            config,
            clock,
            self._motion,
            self.servo,
            self.interlock,
            self.events,
            self.state,
            self.deadlines,
            position_filter_config,
            max_frame_step_fov=self.settings.max_frame_step_fov,
            scans_in_memory=self.settings.scans_in_memory,
        )
        self._acquisition = Acquisition(
            clock,
            devices,
            self._motion,
            self._scans,
            self.state,
            self.frames,
            self.mosaic_updates,
            self._mosaicker_config.max_bridge_frames,
            self._fault,
        )
        self._targeting = Targeting(
            config.laser,
            config.workspace,
            clock,
            self._motion,
            self.interlock,
            self.events,
            self.state,
            devices,
            self._acquisition,
            self.deadlines,
            1.0 / self._probe.fps,
            settings.target_tolerance_um,
            settings.target_iterations,
            self._fault,
            self._read_tip_um,
            # The aim waits for a frame taken at rest as long as the camera may be late before it counts as gone: 2 s
            # faulted live aims on a machine loaded by a stress process.
            confirm_timeout_s=settings.camera_gone_fault_s,
        )
        telemetry_every_ticks = max(1, round(config.rates.daq_hz / settings.telemetry_hz))
        self._tick = ControlTick(
            config,
            devices,
            self._motion,
            self._scans,
            self._targeting,
            self._acquisition,
            self.servo,
            self.interlock,
            self.state,
            self.deadlines,
            CameraWatch(
                self.deadlines.limit_s(1.0 / config.active_probe.fps),
                settings.camera_gone_fault_s,
                1.0 / config.active_probe.fps,
                self.events,
            ),
            self.telemetry,
            lambda: self.loop_stats,
            settings.readback_every_ticks,
            telemetry_every_ticks,
            self._fault,
        )
        self._runner = runner_for(
            config,
            clock,
            settings,
            devices,
            self._motion,
            self.servo,
            self._tick,
            self._acquisition,
            self._fault,
            self.events,
        )
        self._calibration_store = None if calibration_dir is None else CalibrationStore(calibration_dir, config.probe)
        self._wire_state_machine()
        if self._calibration_store is not None:
            self._load_calibration(self._calibration_store)

    # ----------------------------------------------------------------------------------------- state machine wiring

    def _wire_state_machine(self) -> None:
        state = self.state
        state.on_enter(S.estop, lambda tr: self._halt("e-stop", ScanStatus.aborted))
        state.on_enter(S.estop, lambda tr: self._targeting.shut_off_laser("e-stop"))
        state.on_enter(S.estop, lambda tr: self.interlock.estop())
        state.on_enter(S.fault, lambda tr: self._halt("fault", ScanStatus.faulted))
        state.on_enter(S.fault, lambda tr: self._targeting.shut_off_laser(f"fault: {self._fault_cause()}"))
        state.on_enter(S.fault, lambda tr: self.interlock.fault(self._fault_cause()))
        state.on_exit(S.laser_armed, self._leave_armed)
        state.on_exit(S.moving_to_target, lambda tr: self._targeting.end_moves())
        for transitional in COMPLETES_TO:
            # What a state waited for ends with it, however it is left (complete, abort, power off, fault, e-stop).
            state.on_exit(transitional, lambda tr: self.deadlines.clear())
        state.set_gate(C.start_scan, self._gate_scan)
        state.set_gate(C.move_to_target, self._targeting.gate_move)
        state.set_gate(C.arm_laser, self._targeting.gate_arm)
        state.set_gate(C.fire_laser, self._targeting.gate_fire)
        state.set_gate(C.connect, self._motors.gate_connect)
        state.set_gate(C.power_on, self._motors.gate_power_on)
        state.set_gate(C.reset, self._motors.gate_reset)
        self.events.subscribe(lambda event: self.state_updates.publish(state_update(event, self.state)))

    def _leave_armed(self, transition: Transition) -> None:
        if transition.to_state is not S.firing:
            self.interlock.disarm(f"left laser_armed ({transition.trigger})")

    def _halt(self, why: str, scan_status: ScanStatus) -> None:
        """Entry action of estop and fault: hold still from the next tick on, end the scan keeping its results."""
        with self._lock:
            self._motion.hold_here()
            self._acquisition.routine = None
            self._targeting.forget_pulse()
            self._scans.end_unfinished_locked(scan_status)
        log.warning("motion halted: %s", why)

    def _read_tip_um(self) -> tuple[float, float]:
        """The tip where the encoders read it now (the motors' newest answers, through the forward model)."""
        x_um, y_um = self._forward_table.tip_um(*self.devices.motors.measured_deg())
        return float(x_um), float(y_um)

    def _fault_cause(self) -> str:
        return self.state.state_snapshot().fault_cause or "fault"

    def _fault(self, cause: str) -> None:
        log.error("fault: %s", cause)
        self.state.enter_fault(cause)

    # --------------------------------------------------------------------------------------------------- running

    def start(self) -> None:
        """Run live on a real clock: the control loop and the acquisition thread (engine.runner.LiveRunner)."""
        self._runner.start()

    def stop(self) -> None:
        self._runner.stop()
        self._runner.close_mosaicker(self._acquisition.mosaicker)

    def advance_to(self, t_s: float) -> None:
        """VirtualClock: run every control tick and camera frame due up to t_s, in time order."""
        self._runner.advance_to(t_s)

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

    # ------------------------------------------------------------------------------------------------- commands

    def _decide(self, command: Command, source: str, **details: JsonValue) -> Decision:
        return self.state.request(command, source=source, **details)

    def _refuse(self, command: Command, source: str, reason: str) -> Decision:
        """A refusal decided before the state machine (an invalid argument): logged like any refusal."""
        current = self.state.current
        self.events.append(
            EventCode.command_refused,
            f"{command.value} refused in {current.value}: {reason}",
            command=command.value,
            source=source,
            reason=reason,
        )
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
            self._home()
        return decision

    def home(self, source: str = "local") -> Decision:
        """Move the tip back to the workspace centre; the enabled controllers follow their analog set-values (the
        encoders' zero is the mechanism's rest position, set at connect)."""
        decision = self._decide(C.home, source)
        if decision.accepted:
            self._home()
        return decision

    def _home(self) -> None:
        """The homing move to the workspace centre, held to the deadline of its distance at the approach speed."""
        move = self._motion.start_move(np.zeros(2))
        self.deadlines.start(
            DeadlineSlot.operation,
            "homing: the move to the workspace centre",
            move.duration_s + self.settings.settle_s,
            self.clock.now_s(),
        )

    def power_off(self, source: str = "local") -> Decision:
        """Hold still and switch the motor controllers' power stages off; if they do not confirm, fault."""
        decision = self._decide(C.power_off, source)
        if decision.accepted:
            self._halt("power off", ScanStatus.aborted)
            failure = self._motors.power_off()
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
            self._targeting.rearm_laser()
        return decision

    def move_by(self, offset_um: np.ndarray, speed_um_s: float) -> tuple[np.ndarray, float]:
        """For calibration routines: move the tip by offset_um from where it is commanded; returns the start and the
        move's duration (s)."""
        start = self.commanded_um
        move = self._motion.start_move(start + np.asarray(offset_um, dtype=float), speed_um_s)
        return start, move.duration_s

    @property
    def tip_arrived(self) -> bool:
        """The encoders' readback is where the tip is commanded (engine.motion_control.MotionControl.arrived)."""
        return self._motion.arrived()

    def start_deadline(self, slot: DeadlineSlot, what: str, planned_s: float, waits_for_camera: bool = False) -> None:
        """For calibration routines: from now, `what` must end within the deadline of planned_s (and the time the
        camera may be late, when it waits for frames), or fault."""
        extra_s = self.settings.camera_gone_fault_s if waits_for_camera else 0.0
        self.deadlines.start(slot, what, planned_s, self.clock.now_s(), extra_s)

    def end_deadline(self, slot: DeadlineSlot) -> None:
        """For calibration routines: what the slot's deadline waited for has ended in time."""
        self.deadlines.end(slot)

    # ---- calibration

    @property
    def bundle_calibration(self) -> BundleCalibration | None:
        pipeline = self._acquisition.pipeline
        return None if pipeline is None else pipeline.calibration

    def capture_background(self, source: str = "local") -> Decision:
        """Average darkfield frames (the operator holds the probe off the tissue) and calibrate the bundle on them."""
        return self._start_routine(BackgroundRoutine(self), source)

    def calibrate_phi(self, source: str = "local") -> Decision:
        """Repeated linear x scans; fit the rotation phi (and report the scale) between mosaic and drive axes."""
        if self._acquisition.pipeline is None:
            return self._refuse(C.calibrate, source, "capture the darkfield background first")
        return self._start_routine(PhiRoutine(self), source)

    def _start_routine(self, routine: CalibrationRoutine, source: str) -> Decision:
        decision = self._decide(C.calibrate, source, routine=routine.name)
        if decision.accepted:
            with self._lock:
                self._acquisition.routine = routine
            routine.begin(self.clock.now_s())
        return decision

    def finish_routine(self, ok: bool, code: EventCode, message: str, **details: JsonValue) -> None:
        """A calibration routine's end: logged, saved when it succeeded, and the state leaves calibrating."""
        with self._lock:
            self._acquisition.routine = None
        self.events.append(code, message, **details)
        if ok:
            self._save_calibration()
            self.state.complete(S.calibrating)
        else:
            self.state.request(C.abort_scan, source="engine", reason=message)

    def install_pipeline(self, background: np.ndarray, bundle: BundleCalibration | None = None) -> None:
        """Start tracking with a fresh mosaicker on a darkfield background and the bundle measured on it (calibrated
        here when None)."""
        bundle = calibrate_bundle(background) if bundle is None else bundle
        self.background = background
        pipeline = ImagingPipeline(bundle, background=background)
        self._runner.close_mosaicker(self._acquisition.mosaicker)
        self._acquisition.install(
            pipeline,
            self._runner.new_mosaicker(pipeline, background, self._probe.um_per_camera_px, self._mosaicker_config),
        )

    def install_calibration(self, calibration: ProbeCalibration) -> None:
        self.calibration = calibration
        self._acquisition.image_to_drive = ImageToDrive(calibration.scale, math.radians(calibration.phi_deg))

    def _load_calibration(self, store: CalibrationStore) -> None:
        """At start-up: the newest calibration of this probe in the store, with its background, if there is one."""
        loaded = store.load_newest()
        if loaded is None:
            return
        calibration, background = loaded
        self.install_calibration(calibration)
        details: JsonDict = {"phi_deg": calibration.phi_deg, "created_utc": calibration.created_utc.isoformat()}
        if background is not None:
            self.install_pipeline(background)
            details["background_file"] = calibration.background_file
        self.events.append(
            EventCode.calibration_loaded,
            f"calibration of {calibration.created_utc:%Y-%m-%d %H:%M} UTC loaded",
            **details,
        )

    def _save_calibration(self) -> None:
        """Persist phi, the bundle and the background (when both are known) so the next start-up loads them."""
        store = self._calibration_store
        if store is None or self.calibration is None:
            return
        self.calibration, path = store.save(self.calibration, self.background, self.bundle_calibration)
        self.events.append(EventCode.calibration_saved, f"calibration saved to {path.name}", file=str(path))

    # ---- scans

    def validate_plan(self, plan: ScanPlan) -> PlanFigures:
        """Dry-run a plan: its figures, or PlanError naming the field or the first point outside the workspace."""
        return self._scans.validate_plan(plan)

    def _gate_scan(self) -> str | None:
        if self._acquisition.pipeline is None:
            return "capture the darkfield background first"
        if self._acquisition.image_to_drive is None:
            return "calibrate phi first"
        return None

    def start_scan(self, plan: ScanPlan, source: str = "local") -> tuple[Decision, ScanRecord | None]:
        """Validate and start a scan: approach its start point, settle, then scan; the mosaic starts fresh."""
        try:
            trajectory = self._scans.trajectory_of(plan)
        except PlanError as error:
            return self._refuse(C.start_scan, source, f"invalid plan: {error}"), None
        decision = self._decide(C.start_scan, source, pattern=plan.pattern.value)
        if not decision.accepted:
            return decision, None
        return decision, self._scans.start(plan, trajectory, self._acquisition.new_mosaic)

    def pause(self, source: str = "local") -> Decision:
        if self._scans.approaching:
            return self._refuse(C.pause, source, "the probe is still approaching the scan's start point")
        decision = self._decide(C.pause, source)
        if decision.accepted:
            self._scans.pause()
        return decision

    def resume(self, source: str = "local") -> Decision:
        decision = self._decide(C.resume, source)
        if decision.accepted:
            self._scans.resume()
        return decision

    def stop_scan(self, source: str = "local") -> Decision:
        """End the scan cleanly where it is; its mosaic and records are kept (status stopped)."""
        decision = self._decide(C.stop_scan, source)
        if decision.accepted:
            with self._lock:
                self._scans.end_locked(ScanStatus.stopped)
        return decision

    def abort_scan(self, source: str = "local") -> Decision:
        """Abandon the scan (or calibration, or move): motion holds at once; what was recorded is kept, as aborted."""
        decision = self._decide(C.abort_scan, source)
        if decision.accepted:
            with self._lock:
                self._acquisition.routine = None
                self._scans.end_unfinished_locked(ScanStatus.aborted)
                self._motion.hold_here()
        return decision

    @property
    def current_scan(self) -> ScanRecord | None:
        return self._scans.current

    @property
    def scans(self) -> list[ScanRecord]:
        """The session's newest scans (at most EngineSettings.scans_in_memory), newest last."""
        return self._scans.records

    def refined_mosaic(self, record: ScanRecord) -> Mosaic | None:
        """The scan's mosaic composed from the globally refined keyframe positions (engine.global_positioning), the
        one to export; None when the mosaicker runs in the vision process (its keyframes are not here: the live
        mosaic is exported) or global positioning is off. A full solve and a composition: call it once the scan has
        ended, off the control loop."""
        mosaicker = self._acquisition.mosaicker
        if not isinstance(mosaicker, Mosaicker) or record.mosaic is None:
            return None
        return mosaicker.keyframe_mosaic(of=record.mosaic)

    # ---- laser

    def set_target(self, x_um: float, y_um: float, source: str = "local") -> Decision:
        """Aim the laser at a point of the mosaic (mosaic frame, um)."""
        if not (math.isfinite(x_um) and math.isfinite(y_um)):
            return self._refuse(C.set_target, source, "target coordinates must be finite numbers")
        if self._acquisition.mosaicker is None:
            return self._refuse(C.set_target, source, "there is no mosaic to aim on: capture the background and scan")
        out_of_reach = self._targeting.reach_error(np.array([x_um, y_um]))
        if out_of_reach is not None:
            return self._refuse(C.set_target, source, out_of_reach)
        decision = self._decide(C.set_target, source, target_um=[x_um, y_um])
        if decision.accepted:
            scan = self._scans.current
            self._targeting.set_target(x_um, y_um, None if scan is None else scan.scan_id)
        return decision

    def unimaged_target_error(self, x_um: float, y_um: float) -> str | None:
        """Why (x_um, y_um) is no place for the laser target because nothing was imaged there on the latest scan's
        mosaic, or None: a target is picked on tissue the surgeon has seen, never on the empty canvas around it."""
        scan = self._scans.current
        if scan is None:
            return "there is no mosaic to aim on yet: scan the area first"
        if not scan.mosaic.holds_data_at(x_um, y_um):
            return (
                f"nothing was imaged at ({x_um:.0f}, {y_um:.0f}) um of scan {scan.scan_id}'s mosaic: "
                "place the target on the imaged tissue"
            )
        return None

    def laser_reach_error(self, x_um: float, y_um: float) -> str | None:
        """Why the laser cannot be aimed at (x_um, y_um) of the mosaic, or None (engine.targeting.reach_error)."""
        return self._targeting.reach_error(np.array([x_um, y_um], dtype=float))

    def move_to_target(self, source: str = "local") -> Decision:
        """Bring the laser fibre over the target: move by the visual error, settle, re-measure, repeat."""
        decision = self._decide(C.move_to_target, source)
        if decision.accepted:
            self._targeting.begin_move()
        return decision

    def arm_laser(self, source: str = "local") -> Decision:
        return self._decide(C.arm_laser, source)

    def disarm_laser(self, source: str = "local") -> Decision:
        return self._decide(C.disarm_laser, source)

    def fire_laser(self, source: str = "local") -> Decision:
        """One super pulse where the fibre points; the state reads firing for the pulse, then ready."""
        decision = self._decide(C.fire_laser, source)
        failure = self._targeting.take_fire_failure()
        if failure is not None:
            self._fault(failure)
        elif decision.accepted:
            self._targeting.fire(fired_by=source)
        return decision

    # ---- read-outs

    @property
    def estimate(self) -> FrameEstimate | None:
        return self._acquisition.last_estimate

    @property
    def loop_stats(self) -> LoopTimingStats:
        """The 1 kHz loop's timing, wherever it runs."""
        return self._runner.loop_stats

    @property
    def loop_scheduler(self) -> str:
        """How the 1 kHz loop is scheduled, and where."""
        return self._runner.loop_scheduler

    @property
    def camera_frame_rate_hz(self) -> float:
        """Frames per second the camera delivers now (0 before two frames)."""
        return self._acquisition.frame_rate_hz

    @property
    def commanded_um(self) -> np.ndarray:
        return self._motion.last_commanded_um.copy()

    @property
    def frames_seen(self) -> int:
        return self._acquisition.frames_seen

    @property
    def acquisition_delays_s(self) -> deque[float]:
        """Per servoed frame: from its acquisition (mid-exposure) to the correction computed from it."""
        return self._acquisition.acquisition_delays_s

    @property
    def pipeline_delays_s(self) -> deque[float]:
        """Per servoed frame: from the camera delivering it to the correction (the console's own share)."""
        return self._acquisition.pipeline_delays_s

    def status(self) -> EngineStatus:
        return engine_status(
            self.state,
            self._acquisition,
            self.calibration,
            self.loop_stats,
            self.interlock,
            self.clock.now_s(),
            self._scans.current,
            self._targeting.placed,
        )
