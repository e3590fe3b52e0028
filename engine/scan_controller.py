"""A scan's life once the state machine has accepted it: approach its start point, settle, scan (pausable), end.

The scan's record keeps everything it measured whatever ends it (completed, stopped, aborted, e-stop, fault); the
engine keeps the session's newest records in `records` (EngineSettings.scans_in_memory), newest last.

Deadlines (engine.deadlines): the approach must end (moved, settled, arrived) within the deadline of its distance at
the approach speed and the settle, and the scan within that of its remaining planned duration at the speed in force,
planned again whenever the speed changes (the pacer slowing it, a resume); a paused scan holds still, waiting for the
surgeon, with no deadline.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import numpy as np

from engine.clock import Clock
from engine.config import InstrumentConfig
from engine.deadlines import DeadlineSlot, DeadlineWatch
from engine.events import EventCode, EventLog, scan_end_code
from engine.instrument_state import InstrumentState, InstrumentStateMachine
from engine.laser_interlock import LaserInterlock
from engine.mosaic import Mosaic
from engine.mosaicker import FrameEstimate
from engine.motion import MotionProgram, ScanMotion
from engine.motion_control import MotionControl
from engine.ports import Frame
from engine.position_filter import EstimateSource, PositionEstimate, PositionFilter, PositionFilterConfig, Transition
from engine.scan_pacing import ScanPacer, peak_speed_um_s
from engine.scan_record import ScanRecord, ScanStatus
from engine.servo import VisualServo
from engine.trajectory import PlanFigures, ScanPlan, Trajectory, build_trajectory, check_workspace, plan_figures
from engine.vectors import pair

S = InstrumentState


_PACE_EVERY_S = 0.1
"""How often a running scan's speed is matched to the frames received."""
_RESTORE_AFTER_S = 1.0
"""A slowed scan returns to its planned speed once the frames have kept up with it for this long."""


class ScanController:
    """Owns the current scan (its record, its motion program, where its first accepted estimate was) and the
    session's past scans. The current scan's fields are under the engine's lock (MotionControl.lock): the control
    tick advances the scan's phases, the acquisition adds its estimates, the commands start, pause and end it."""

    def __init__(
        self,
        config: InstrumentConfig,
        clock: Clock,
        motion: MotionControl,
        servo: VisualServo,
        interlock: LaserInterlock,
        events: EventLog,
        state: InstrumentStateMachine,
        deadlines: DeadlineWatch,
        filter_config: PositionFilterConfig | None = None,
        max_frame_step_fov: float = 0.1,
        scans_in_memory: int = 4,
    ) -> None:
        if scans_in_memory < 1:
            raise ValueError(f"scans_in_memory must be at least 1, got {scans_in_memory}")
        self._scans_in_memory = scans_in_memory
        self._config = config
        self._probe = config.active_probe
        self._clock = clock
        self._lock: threading.RLock = motion.lock
        self._motion = motion
        self._servo = servo
        self._interlock = interlock
        self._events = events
        self._state = state
        self._deadlines = deadlines
        self.current: ScanRecord | None = None
        self.scan_motion: ScanMotion | None = None
        self.position_filter = PositionFilter(filter_config)
        """The fused estimate of the running scan (engine.position_filter), fed by record_estimate()."""
        self.records: list[ScanRecord] = []
        self._max_frame_step_um = max_frame_step_fov * self._probe.fov_um
        self._pacer: ScanPacer | None = None
        self._paced_at_s = -math.inf
        self._full_speed_since_s: float | None = None

    # --- plans ----------------------------------------------------------------------------------------------------

    def trajectory_of(self, plan: ScanPlan) -> Trajectory:
        """The plan's trajectory, or PlanError naming the field or the first point outside the workspace."""
        trajectory = build_trajectory(plan, self._config)
        check_workspace(trajectory, self._config.workspace)
        return trajectory

    def validate_plan(self, plan: ScanPlan) -> PlanFigures:
        return plan_figures(self.trajectory_of(plan), self._probe)

    # --- lifecycle --------------------------------------------------------------------------------------------------

    def start(self, plan: ScanPlan, trajectory: Trajectory, new_mosaic: Callable[[], Mosaic]) -> ScanRecord:
        """An accepted scan: a fresh mosaic, the approach to its start point (the scan itself starts once settled)."""
        with self._lock:
            figures = plan_figures(trajectory, self._probe)
            record = ScanRecord(plan=trajectory.plan, figures=figures, mosaic=new_mosaic())
            self.current = record
            self.records.append(record)
            # Older scans live in the archive (server.results), not in memory: a session scanning for hours kept
            # every mosaic and grew by some 30 MB a scan.
            del self.records[: -self._scans_in_memory]
            self.scan_motion = ScanMotion(trajectory, t_start_s=math.inf)
            approach = self._motion.start_move(trajectory.xy_um[0].copy())
            self._servo.set_enabled(plan.servo)
            self._interlock.scanning = True
        self._deadlines.start(
            DeadlineSlot.step,
            f"scan {record.scan_id}: the approach to its start point",
            approach.duration_s + self._motion.settle_s,
            self._clock.now_s(),
        )
        self._events.append(
            EventCode.scan_started,
            f"scan {record.scan_id} started ({plan.pattern.value})",
            scan_id=record.scan_id,
            plan=plan.model_dump(mode="json"),
        )
        return record

    @property
    def approaching(self) -> bool:
        scan = self.current
        return scan is not None and scan.status is ScanStatus.approaching

    def servo_applies_to(self, motion: MotionProgram) -> bool:
        """The servo's correction is added while the scan's own motion plays (not while approaching or holding)."""
        return self.current is not None and not self.current.finished and motion is self.scan_motion

    def advance(self, t_s: float, motion: MotionProgram) -> None:
        """From the control tick in scanning or paused: the approach settled, or the scan's motion done."""
        scan, scan_motion = self.current, self.scan_motion
        if scan is None or scan_motion is None or scan.finished:
            return
        if scan.status is ScanStatus.approaching and motion.done(t_s):
            self._motion.after_settle(t_s, lambda: self._begin_scanning(t_s))
        elif scan.status is ScanStatus.running and scan_motion.done(t_s):
            with self._lock:
                self.end_locked(ScanStatus.completed)
            self._state.complete(S.scanning)
        elif scan.status is ScanStatus.running:
            self._pace(t_s, scan, scan_motion)

    def _pace(self, t_s: float, scan: ScanRecord, scan_motion: ScanMotion) -> None:
        """At most every _PACE_EVERY_S: the scan clock's speed for the frames the camera delivers (engine.scan_pacing),
        changed when it differs by more than a tenth from the one in force, and told to the surgeon when it first
        slows and when it is back to the plan."""
        pacer = self._pacer
        if pacer is None or t_s - self._paced_at_s < _PACE_EVERY_S:
            return
        self._paced_at_s = t_s
        factor = pacer.factor(t_s)
        current = scan_motion.speed_factor
        if factor == 1.0 and current < 1.0:
            # Back to the plan only once the frames have kept up for a while: a busy machine's frame rate swings.
            if self._full_speed_since_s is None:
                self._full_speed_since_s = t_s
            if t_s - self._full_speed_since_s < _RESTORE_AFTER_S:
                return
        else:
            self._full_speed_since_s = None
            if abs(factor - current) <= 0.1 * current:
                return
        with self._lock:
            scan_motion.set_speed_factor(t_s, factor)
            self._motion.set(scan_motion, self.servo_applies_to(scan_motion))
            scan.slowest_speed_factor = min(scan.slowest_speed_factor, factor)
        self._plan_run_deadline(t_s, scan, scan_motion)
        interval_s = pacer.frame_interval_s(t_s)
        rate_hz = 0.0 if not interval_s else 1.0 / interval_s
        if factor < 1.0 and current == 1.0:
            self._events.append(
                EventCode.scan_slowed,
                f"scan slowed to {100 * factor:.0f} % of its planned speed: the camera delivers {rate_hz:.0f} frames "
                f"a second, too few to keep the mosaic joined at full speed",
                scan_id=scan.scan_id,
                speed_factor=factor,
                frame_rate_hz=rate_hz,
            )
        elif factor == 1.0:
            self._events.append(
                EventCode.scan_speed_restored,
                f"scan back to its planned speed: the camera delivers {rate_hz:.0f} frames a second",
                scan_id=scan.scan_id,
                frame_rate_hz=rate_hz,
            )

    def _begin_scanning(self, t_s: float) -> None:
        with self._lock:
            scan, old = self.current, self.scan_motion
            if scan is None or old is None:
                return
            self._servo.reset()
            self.position_filter.reset()
            self.scan_motion = ScanMotion(old.trajectory, t_start_s=t_s)
            self._pacer = ScanPacer(self._max_frame_step_um, peak_speed_um_s(old.trajectory))
            self._paced_at_s = t_s
            self._full_speed_since_s = None
            self._motion.set(self.scan_motion, self.servo_applies_to(self.scan_motion))
            scan.status = ScanStatus.running
            scan.t_started_s = t_s
            scan.origin_drive_um = pair(self._motion.last_commanded_um)
        self._plan_run_deadline(t_s, scan, self.scan_motion)

    def _plan_run_deadline(self, t_s: float, scan: ScanRecord, scan_motion: ScanMotion) -> None:
        """The scan must end within the deadline of what is left of its plan at the speed in force."""
        remaining_s = max(scan_motion.trajectory.duration_s - scan_motion.scan_time_s(t_s), 0.0)
        self._deadlines.start(
            DeadlineSlot.step,
            f"scan {scan.scan_id}: its {scan.plan.pattern.value} at {100 * scan_motion.speed_factor:.0f} % of the "
            "planned speed",
            remaining_s / scan_motion.speed_factor,
            t_s,
        )

    def end_locked(self, status: ScanStatus) -> None:
        """End the current scan with status, the tip held where it is; under the lock."""
        scan = self.current
        if scan is None:
            return
        scan.status = status
        scan.t_ended_s = self._clock.now_s()
        self._motion.hold_here()
        self._interlock.scanning = False
        self._events.append(
            scan_end_code(status.value),
            f"scan {scan.scan_id} {status.value}",
            scan_id=scan.scan_id,
            status=status.value,
            frames=len(scan.estimates),
        )

    def end_unfinished_locked(self, status: ScanStatus) -> None:
        """End the current scan with status if it has not ended yet (e-stop, fault, abort); under the lock."""
        if self.current is not None and not self.current.finished:
            self.end_locked(status)

    def pause(self) -> None:
        """An accepted pause: the scan's motion stops where it is, to resume from there."""
        scan_motion = self.scan_motion
        if scan_motion is None:
            return
        with self._lock:
            scan_motion.pause(self._clock.now_s())
            program = self._motion.program
            self._motion.set(program, self.servo_applies_to(program))
            if self.current is not None:
                self.current.status = ScanStatus.paused
        self._deadlines.end(DeadlineSlot.step)

    def resume(self) -> None:
        scan_motion = self.scan_motion
        if scan_motion is None:
            return
        now_s = self._clock.now_s()
        with self._lock:
            scan_motion.resume(now_s)
            if self._pacer is not None:
                self._pacer.resume(now_s)
            program = self._motion.program
            self._motion.set(program, self.servo_applies_to(program))
            scan = self.current
            if scan is not None:
                scan.status = ScanStatus.running
        if scan is not None:
            self._plan_run_deadline(now_s, scan, scan_motion)

    # --- from the acquisition ---------------------------------------------------------------------------------------

    def record_estimate(
        self,
        scan: ScanRecord,
        frame: Frame,
        estimate: FrameEstimate,
        est_drive_um: np.ndarray,
        vision_variance_um2: float,
        calibrated: bool,
    ) -> None:
        """A running scan's frame: its estimate kept and fused with the kinematics at its exposure time
        (engine.position_filter), and (servoed scans, once phi is calibrated) the servo fed with the fused position
        relative to the scan's first registration against the planned one. vision_variance_um2: the registration's
        variance in the drive frame (um^2 per axis)."""
        scan.estimates.append(estimate)
        if self._pacer is not None:
            self._pacer.on_frame(frame.t_acq_s, self._clock.now_s())
        scan_motion = self.scan_motion
        if scan_motion is None:
            return
        kinematic_um = self._motion.kinematic_at(frame.t_acq_s)
        if kinematic_um is None:
            return
        fused = self.position_filter.update(
            frame.t_acq_s,
            kinematic_um,
            est_drive_um if estimate.accepted and calibrated else None,
            vision_variance_um2,
            vision_restarted=estimate.anchored,
        )
        origin = self.position_filter.origin_um
        if fused is None or origin is None:
            return
        scan.add_position(fused)
        if fused.transition is not None:
            self._report(scan, fused)
        scan_t_s = scan_motion.scan_time_s(frame.t_acq_s)
        planned = scan_motion.planned_at_scan_time(scan_t_s) - scan_motion.trajectory.xy_um[0]
        relative = np.asarray(fused.position_um) - np.asarray(origin)
        if scan.plan.servo and calibrated and not scan_motion.paused:
            if fused.source is EstimateSource.kinematics:
                self._servo.release(frame.t_acq_s)
            else:
                self._servo.update(frame.t_acq_s, relative, planned, valid=True)

    def _report(self, scan: ScanRecord, fused: PositionEstimate) -> None:
        """The estimate's source changed to or from the kinematics: an event in the surgeon's words."""
        sigma = f"about {fused.sigma_um:.0f} um"
        if fused.transition is Transition.vision_restored:
            code = EventCode.tracking_restored
            message = f"camera tracking agrees with the scanner again: position from the camera ({sigma})"
        elif fused.transition is Transition.vision_lost:
            code = EventCode.tracking_lost
            message = f"no usable camera image: position from the scanner's motion alone ({sigma})"
        else:
            code = EventCode.tracking_diverged
            message = (
                "camera tracking disagrees with the scanner's motion more than the tissue can move: "
                f"position from the scanner's motion alone ({sigma})"
            )
        assert fused.transition is not None
        self._events.append(
            code,
            message,
            scan_id=scan.scan_id,
            reason=fused.transition.value,
            source=fused.source.value,
            sigma_um=round(fused.sigma_um, 2),
        )
