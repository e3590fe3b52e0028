"""Laser aiming and firing: a target picked on the mosaic, the fibre brought over it by the visual error, one pulse.

The aim is closed on the mosaic, not on the drive: each move goes by the drive-frame displacement between where the
mosaic says the probe is and where the fibre (offset from the probe's centre by the laser's known offset) must be,
and after each move the tip settles and the position is measured again, until the residual is within tolerance.
"Measured again" means by a frame exposed after the tip came to rest and registered on the tissue: on a busy
machine the newest estimate can be of a frame taken during the move, or a prediction standing in for a rejected
frame, and an aim confirmed by either is an aim at where the probe was, or was guessed to be.
The laser interlock (engine.laser_interlock) decides whether arming and firing are allowed; this module keeps the
bookkeeping of what was aimed at and when the pulse ends.

Deadlines (engine.deadlines): each aiming move must end (moved, settled, arrived) within the deadline of its
distance at the approach speed and the settle; the whole aim within the deadline of its first move and, for each
refinement allowed (target_iterations), a settle and a frame period; a pulse within that of its length.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np

from engine.acquisition import Acquisition
from engine.clock import Clock
from engine.config import LaserConfig, WorkspaceConfig
from engine.deadlines import DeadlineSlot, DeadlineWatch
from engine.engine_devices import EngineDevices
from engine.events import EventCode, EventLog
from engine.instrument_state import InstrumentState, InstrumentStateMachine
from engine.laser_interlock import LaserInterlock
from engine.motion import MoveTo
from engine.motion_control import MotionControl
from engine.ports import LaserHealth
from engine.telemetry import LaserTargetStatus
from engine.vectors import pair

log = logging.getLogger(__name__)

S = InstrumentState


class Targeting:
    """Owns the target (mosaic frame, um; under the engine's lock), the count of aiming moves so far, and the end of
    the pulse in progress. Reads the probe's position on the mosaic and the calibration from the acquisition."""

    def __init__(
        self,
        laser_config: LaserConfig,
        workspace: WorkspaceConfig,
        clock: Clock,
        motion: MotionControl,
        interlock: LaserInterlock,
        events: EventLog,
        state: InstrumentStateMachine,
        devices: EngineDevices,
        acquisition: Acquisition,
        deadlines: DeadlineWatch,
        frame_period_s: float,
        tolerance_um: float,
        max_iterations: int,
        fault: Callable[[str], None],
        read_tip_um: Callable[[], tuple[float, float]],
        confirm_timeout_s: float = 2.0,
    ) -> None:
        self._laser_config = laser_config
        self._workspace = workspace
        self._clock = clock
        self._lock: threading.RLock = motion.lock
        self._motion = motion
        self._interlock = interlock
        self._events = events
        self._state = state
        self._devices = devices
        self._acquisition = acquisition
        self._deadlines = deadlines
        self._frame_period_s = frame_period_s
        self._tolerance_um = tolerance_um
        self._max_iterations = max_iterations
        self._confirm_timeout_s = confirm_timeout_s
        self._fault = fault
        self._read_tip_um = read_tip_um
        self._fire_failure: str | None = None
        self.target_image_um: np.ndarray | None = None
        self._target_scan_id: int | None = None
        self._iteration = 0
        self._fire_end_s: float | None = None
        self._still_from_s = 0.0
        """When the current aiming move ends: only frames exposed from then on measure where it brought the probe."""
        self._pulses_cut_short = 0

    @property
    def _offset_um(self) -> np.ndarray:
        return np.array([self._laser_config.offset_x_um, self._laser_config.offset_y_um])

    def set_target(self, x_um: float, y_um: float, scan_id: int | None) -> None:
        """An accepted target on scan scan_id's mosaic: aimed at afresh (the interlock forgets any earlier aim)."""
        with self._lock:
            self.target_image_um = np.array([x_um, y_um], dtype=float)
            self._target_scan_id = scan_id
        self._interlock.set_target(None)

    @property
    def placed(self) -> LaserTargetStatus | None:
        """The target as placed and the scan it was placed on (None before one), for the state document."""
        with self._lock:
            if self.target_image_um is None:
                return None
            return LaserTargetStatus(target_um=pair(self.target_image_um), scan_id=self._target_scan_id)

    def gate_move(self) -> str | None:
        """Why move_to_target cannot start now, or None."""
        if self.target_image_um is None:
            return "set a target on the mosaic first"
        acquisition = self._acquisition
        if acquisition.mosaicker is None or acquisition.image_to_drive is None or acquisition.last_estimate is None:
            return "the probe's position on the mosaic is not known"
        return self.reach_error(self.target_image_um)

    def reach_error(self, target_image_um: np.ndarray) -> str | None:
        """Why the fibre cannot be brought over target_image_um (mosaic frame, um), or None: the probe would have to
        leave the linear workspace. None too while the calibration or the probe's position is not known (the move's
        gate then refuses for that)."""
        image_to_drive, estimate = self._acquisition.image_to_drive, self._acquisition.last_estimate
        if image_to_drive is None or estimate is None:
            return None
        aim_image = np.asarray(target_image_um, dtype=float) - image_to_drive.to_image(self._offset_um)
        goal = self._motion.last_commanded_um + image_to_drive.to_drive(aim_image - np.asarray(estimate.position_um))
        half_x, half_y = self._workspace.half_width_x_um, self._workspace.half_width_y_um
        if abs(goal[0]) <= half_x and abs(goal[1]) <= half_y:
            return None
        x_um, y_um = (float(v) for v in target_image_um)
        return (
            f"the target ({x_um:.0f}, {y_um:.0f}) um is out of the laser's reach: the probe would have to go to "
            f"({goal[0]:.0f}, {goal[1]:.0f}) um, outside the workspace (|x| <= {half_x:g} um, |y| <= {half_y:g} um)"
        )

    def begin_move(self) -> None:
        """An accepted move_to_target: the first move by the visual error, and the aim's deadline."""
        self._iteration = 0
        self._interlock.moving = True
        _, error = self._aim()
        move = self._move_by(error)
        refinement_s = self._motion.settle_s + self._frame_period_s
        self._deadlines.start(
            DeadlineSlot.operation,
            "laser aim: the move to the target and its refinement",
            move.duration_s + self._motion.settle_s + self._max_iterations * refinement_s,
            self._clock.now_s(),
        )

    def _move_by(self, error_um: np.ndarray) -> MoveTo:
        move = self._motion.start_move(self._motion.last_commanded_um + error_um)
        self._still_from_s = move.t_start_s + move.duration_s
        self._deadlines.start(
            DeadlineSlot.step,
            "laser aim: the move to the target",
            move.duration_s + self._motion.settle_s,
            self._clock.now_s(),
        )
        return move

    def end_moves(self) -> None:
        """Leaving moving_to_target, however (aimed, aborted, faulted): the probe is no longer moving for the laser."""
        self._interlock.moving = False

    def _aim(self) -> tuple[np.ndarray, np.ndarray]:
        """The target and the drive-frame displacement that would put the probe at the aim point, from the newest
        estimate (the move_to_target gate has made sure that the calibration, the target and the estimate are known)."""
        image_to_drive, estimate = self._acquisition.image_to_drive, self._acquisition.last_estimate
        target = self.target_image_um
        if image_to_drive is None or target is None or estimate is None:
            raise RuntimeError("laser aiming needs a calibration, a target and a position estimate")
        aim_image = target - image_to_drive.to_image(self._offset_um)
        return target, image_to_drive.to_drive(aim_image - np.asarray(estimate.position_um))

    def refine(self) -> None:
        """From the control tick once a move has settled: aimed (the state leaves moving_to_target), another move,
        or a fault when the target is not reached in the allowed number of moves. Until a frame exposed at rest has
        registered, nothing is decided (the tick calls again after another settle), for at most confirm_timeout_s."""
        self._deadlines.end(DeadlineSlot.step)
        estimate = self._acquisition.last_estimate
        if estimate is None or not estimate.accepted or estimate.anchored or estimate.t_s < self._still_from_s:
            waited_s = self._clock.now_s() - self._still_from_s
            if waited_s > self._confirm_timeout_s:
                self._fault(
                    f"laser aim: no camera frame registered on the tissue within {self._confirm_timeout_s:g} s of "
                    "the tip coming to rest, so its position over the target is not known"
                )
            return
        target, error = self._aim()
        if float(np.hypot(*error)) <= self._tolerance_um:
            self._interlock.set_target(self._motion.last_commanded_um + self._offset_um)
            self._events.append(
                EventCode.laser_aimed,
                "laser aimed at the target",
                target_um=pair(target),
                residual_um=float(np.hypot(*error)),
                iterations=self._iteration + 1,
            )
            self._state.complete(S.moving_to_target)
            return
        self._iteration += 1
        if self._iteration >= self._max_iterations:
            self._fault(
                f"laser target not reached after {self._iteration} moves (residual {float(np.hypot(*error)):.1f} um)"
            )
            return
        out_of_reach = self.reach_error(target)
        if out_of_reach is not None:
            # The mosaic's view of the probe did not follow the move (or the tissue moved): a further move by the
            # same error would leave the workspace, where the set-point is clamped and the aim never converges.
            self._fault(f"laser aim: after move {self._iteration}, {out_of_reach}")
            return
        self._move_by(error)

    def gate_arm(self) -> str | None:
        self._interlock.hardware_enable_ok = bool(self._devices.laser.interlock_ok())
        decision = self._interlock.arm(self._clock.now_s())
        return None if decision.accepted else decision.reason

    def gate_fire(self) -> str | None:
        """The interlock's decision on a tip reading taken now: the control tick's newest may be a few ticks old, and
        a drive that faulted since (its axis unpowered, the preloaded tube free to spring back) or a readback that
        went stale must refuse the pulse, not be found at the next tick after it. A reading that fails is kept for
        take_fire_failure() (a gate cannot fault the engine itself)."""
        now = self._clock.now_s()
        try:
            tip_um = self._read_tip_um()
        except Exception as error:  # any driver failure refuses the pulse and becomes the engine's fault
            self._fire_failure = f"motion drivers: {error}"
            return f"no tip reading at the pulse: {self._fire_failure}"
        self._interlock.update_position(tip_um, now)
        decision = self._interlock.fire(now)
        return None if decision.accepted else decision.reason

    def take_fire_failure(self) -> str | None:
        """The driver failure that refused the last fire, once (the engine faults with it)."""
        failure, self._fire_failure = self._fire_failure, None
        return failure

    def fire(self, fired_by: str) -> None:
        """An accepted fire: one pulse now; the pulse's end is when the state leaves firing. fired_by (the command's
        source) goes into the pulse event, so the record of every pulse says who delivered it."""
        now = self._clock.now_s()
        try:
            self._devices.laser.fire(now)
        except Exception as error:  # any driver failure is a fault, never an exception out of the command
            self._fault(f"laser: {error}")
            return
        laser = self._laser_config
        self._fire_end_s = now + laser.pulse_ms / 1000.0
        self._deadlines.start(DeadlineSlot.operation, "laser pulse", laser.pulse_ms / 1000.0, now)
        self._events.append(
            EventCode.laser_pulse,
            "laser pulse delivered",
            power_w=laser.power_w,
            pulse_ms=laser.pulse_ms,
            fired_by=fired_by,
            target_um=None if self.target_image_um is None else pair(self.target_image_um),
            probe_drive_um=pair(self._motion.last_commanded_um),
        )

    def pulse_ended(self, t_s: float) -> bool:
        """From the control tick in firing: True once, when the pulse is over."""
        if self._fire_end_s is not None and t_s >= self._fire_end_s:
            self._fire_end_s = None
            return True
        return False

    def forget_pulse(self) -> None:
        """E-stop or fault: no pulse is waited for."""
        self._fire_end_s = None

    def on_laser_health(self, health: LaserHealth) -> None:
        """From every control tick, what the laser reported when its watchdog was fed: a pulse the enable input cut
        short is reported (and the firing state ends with it); a laser its watchdog latched off is handled by
        _on_watchdog_latch."""
        if health.pulses_cut_short > self._pulses_cut_short:
            self._pulses_cut_short = health.pulses_cut_short
            self._events.append(
                EventCode.laser_pulse_cut_short,
                "laser pulse cut short: the hardware enable input opened during it",
                pulse_ms=self._laser_config.pulse_ms,
            )
            if self._fire_end_s is not None:
                self._fire_end_s = None
                self._state.complete(S.firing)
        if health.latched_off is not None and self._state.current not in (S.fault, S.estop):
            self._on_watchdog_latch(health.latched_off)

    def _on_watchdog_latch(self, why: str) -> None:
        """The laser's hardware held it off by itself because the console fed its watchdog late. The hardware has
        already made it safe; what the engine adds depends on what the laser was doing. A pulse in progress was cut
        short: a fault, as any pulse not delivered as commanded. An armed laser is disarmed (the operator arms
        again, every condition checked afresh). An idle laser only means the console was late (a busy computer):
        a warning, and the latch is cleared, since firing still needs an arming. A laser that cannot be re-armed
        is a fault."""
        if self._fire_end_s is not None or self._state.current is S.firing:
            self._fault(f"laser: {why}")
            return
        was_armed = self._interlock.disarm("the console fed the laser's watchdog too late (a busy computer); arm again")
        try:
            self._devices.laser.rearm()
        except Exception as error:
            self._fault(f"laser: {why}; cannot re-arm: {error}")
            return
        self._events.append(
            EventCode.laser_watchdog_late,
            "The laser was held off for a moment: the console fed its safety watchdog too late (a busy computer)."
            + (" It was disarmed; arm it again." if was_armed else " It is available again."),
            reason=why,
            was_armed=was_armed,
        )

    def shut_off_laser(self, why: str) -> None:
        """E-stop or fault (the states' entry action): the trigger low now and the laser latched off until reset.
        Never raises: the state is entered whatever the driver does, and a driver that fails here is logged."""
        try:
            self._devices.laser.shut_off(why)
        except Exception:
            log.critical("the laser could not be shut off (%s)", why, exc_info=True)
            return
        self._events.append(EventCode.laser_shut_off, f"laser trigger dropped and latched off: {why}", reason=why)

    def rearm_laser(self) -> None:
        """The engine's reset: the laser may fire again (once the interlock allows); a laser that cannot is a fault."""
        try:
            self._devices.laser.rearm()
        except Exception as error:
            self._fault(f"laser: cannot re-arm: {error}")
