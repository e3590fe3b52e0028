"""Laser arming and firing permission, decided in the engine where no UI can bypass it.

The procedure (shared/REFERENCE.md): scan and mosaic, pick a target on the mosaic, move the probe so the laser fibre
is over it, fire one super pulse, re-scan to see the mark. The fibre sits in the tube's channel beside the probe, at
laser_config.offset_x_um / offset_y_um from the probe centre (drive frame), so to put the spot on target T the probe
must go to T - offset: probe_position_for_target() gives that aim point, and "settled" compares the measured probe
tip with it.

Arming is a deliberate, short-lived permission (the dVRK's checkbox before direct control):
- arm() is refused while the interlock is latched by an e-stop or fault, with the hardware enable input open, while
  a scan runs or the probe is commanded to move, without a target, without a fresh tip reading (older than
  position_timeout_s: readings time out when stale), or before the tip has stayed within settle_tolerance_um of the
  aim point for settle_time_s since the last motion ended;
- an armed interlock disarms itself when the arming expires (laser_config.arm_timeout_s), the tip leaves the
  tolerance, the tip reading goes stale, the enable input opens, a scan starts, the probe starts moving, a motion
  command is issued (on_motion) or the target changes;
- fire() permits exactly one pulse and disarms: a second pulse needs a new arm();
- estop() and fault() disarm at once and latch: nothing arms again until reset().
Expiry and staleness are evaluated lazily whenever the interlock is used (the engine also calls tick() every
control cycle so the expiry event is on time). Every arm, disarm, expiry, fire, refusal, latch and reset is a laser
event in the EventLog.

Threads: the control loop calls update_position() (1 kHz or the CAN status rate) while the server thread arms and
fires; every method takes one RLock. The interlock never calls into the state machine, so the state machine may call
it under its own lock (as the arm_laser gate, or from its laser_armed exit action); the engine reconciles the state
machine when the interlock disarms itself (armed turns False while the machine is in laser_armed).

Over 400 lines because every condition for arming and firing lives in one class under one lock on purpose: a safety
decision must be readable, and testable, in one place.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable
from dataclasses import dataclass

from engine.clock import Clock
from engine.config import LaserConfig
from engine.events import EventCode, EventLog
from engine.json_types import JsonDict, JsonValue

# Slack for comparing times built from sums of control-tick periods (0.001 added 200 times is not exactly 0.2).
_TIME_SLACK_S = 1e-9

Point = tuple[float, float]
"""(x, y) in um; inputs take any two numbers (a tuple, a list, a numpy vector)."""


@dataclass(frozen=True)
class InterlockDecision:
    accepted: bool
    reason: str | None


@dataclass(frozen=True)
class InterlockStatus:
    """Everything the UI shows about the laser at one time; arm_refusal is None when arm() would succeed.

    Points are (x, y) in the drive frame; remaining_arm_s is 0 when not armed; position_age_s is None before the
    first tip position and distance_um before a target and a position are both known.
    """

    armed: bool
    remaining_arm_s: float
    arm_timeout_s: float
    arm_refusal: str | None
    target_um: Point | None
    aim_um: Point | None
    measured_tip_um: Point | None
    distance_um: float | None
    settle_tolerance_um: float
    settled_for_s: float
    settle_time_s: float
    position_age_s: float | None
    hardware_enable_ok: bool
    scanning: bool
    moving: bool
    latched_by: str | None
    pulses_permitted: int

    def as_dict(self) -> JsonDict:
        """The JSON form the console reads (points as [x, y] lists)."""
        wire: JsonDict = dict(self.__dict__)
        for key in ("target_um", "aim_um", "measured_tip_um"):
            point = getattr(self, key)
            wire[key] = None if point is None else list(point)
        return wire


def _point(value: Iterable[float], name: str) -> Point:
    try:
        x, y = (float(component) for component in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be two numbers (x, y) in um, got {value!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"{name} must be finite, got ({x}, {y})")
    return x, y


def _finite_time(t_s: float, name: str) -> float:
    t_s = float(t_s)
    if not math.isfinite(t_s):
        raise ValueError(f"{name} must be finite, got {t_s}")
    return t_s


def _format_point(point: Point) -> str:
    return f"({point[0]:.1f}, {point[1]:.1f}) um"


class LaserInterlock:
    """Whether the laser may be armed and fired now; fed by the engine, consulted by the engine and the UI."""

    def __init__(
        self,
        clock: Clock,
        laser_config: LaserConfig,
        events: EventLog,
        settle_tolerance_um: float = 5.0,
        settle_time_s: float = 0.2,
        position_timeout_s: float = 0.1,
    ) -> None:
        for name, value in (
            ("settle_tolerance_um", settle_tolerance_um),
            ("settle_time_s", settle_time_s),
            ("position_timeout_s", position_timeout_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        self._clock = clock
        self._config = laser_config
        self._events = events
        self._settle_tolerance_um = float(settle_tolerance_um)
        self._settle_time_s = float(settle_time_s)
        self._position_timeout_s = float(position_timeout_s)
        self._lock = threading.RLock()
        self._target_um: Point | None = None
        self._aim_um: Point | None = None
        self._measured_um: Point | None = None
        self._measured_t_s: float | None = None
        self._distance_um: float | None = None
        self._within_since_s: float | None = None
        self._scanning = False
        self._moving = False
        self._hardware_enable_ok = False
        self._armed_at_s: float | None = None
        self._latched_by: str | None = None
        self._pulses_permitted = 0

    # -- geometry -------------------------------------------------------------------------------------------------

    def probe_position_for_target(self, target_um: Iterable[float]) -> Point:
        """Where the probe centre must be for the laser spot to land on target_um (drive frame, um)."""
        x, y = _point(target_um, "target_um")
        return x - self._config.offset_x_um, y - self._config.offset_y_um

    # -- inputs from the engine -----------------------------------------------------------------------------------

    @property
    def target_um(self) -> Point | None:
        return self._target_um

    @property
    def aim_um(self) -> Point | None:
        """The probe position for the current target, or None without one."""
        return self._aim_um

    def set_target(self, target_um: Iterable[float] | None) -> None:
        """Set (or clear, with None) the laser target; a different target disarms and restarts the settle time."""
        target = None if target_um is None else _point(target_um, "target_um")
        with self._lock:
            if target == self._target_um:
                return
            self._disarm_locked("target changed")
            self._target_um = target
            self._aim_um = None if target is None else self.probe_position_for_target(target)
            self._distance_um = None
            self._within_since_s = None

    def update_position(self, measured_tip_um: Iterable[float], t_s: float) -> None:
        """A probe-tip reading measured at t_s (drive frame, um): tracks the settle time and guards an armed laser."""
        x, y = _point(measured_tip_um, "measured_tip_um")
        t_s = _finite_time(t_s, "t_s")
        with self._lock:
            self._check_armed_locked(self._clock.now_s())
            self._measured_um = (x, y)
            self._measured_t_s = t_s
            if self._aim_um is None:
                self._distance_um = None
                self._within_since_s = None
                return
            self._distance_um = math.hypot(x - self._aim_um[0], y - self._aim_um[1])
            if self._distance_um > self._settle_tolerance_um:
                self._within_since_s = None
                self._disarm_locked(
                    f"probe tip left the aim point ({self._distance_um:.1f} um from it, "
                    f"tolerance {self._settle_tolerance_um:.1f} um)"
                )
            elif self._scanning or self._moving:
                self._within_since_s = None
            elif self._within_since_s is None:
                self._within_since_s = t_s

    @property
    def scanning(self) -> bool:
        return self._scanning

    @scanning.setter
    def scanning(self, value: bool) -> None:
        with self._lock:
            self._scanning = bool(value)
            if self._scanning:
                self._within_since_s = None
                self._disarm_locked("a scan started")

    @property
    def moving(self) -> bool:
        """A commanded motion (homing, calibration, a move to the target) is in progress."""
        return self._moving

    @moving.setter
    def moving(self, value: bool) -> None:
        with self._lock:
            self._moving = bool(value)
            if self._moving:
                self._within_since_s = None
                self._disarm_locked("the probe started moving")

    @property
    def hardware_enable_ok(self) -> bool:
        """The laser's hardware interlock input (engine.ports.Laser.interlock_ok); open until told otherwise."""
        return self._hardware_enable_ok

    @hardware_enable_ok.setter
    def hardware_enable_ok(self, value: bool) -> None:
        with self._lock:
            self._hardware_enable_ok = bool(value)
            if not self._hardware_enable_ok:
                self._disarm_locked("hardware enable input opened")

    def on_motion(self, command: str) -> None:
        """A motion command was issued: arming is cancelled and the settle time starts again."""
        with self._lock:
            self._within_since_s = None
            self._disarm_locked(f"motion command {command}")

    # -- arming and firing ----------------------------------------------------------------------------------------

    def _now(self, now_s: float | None) -> float:
        return self._clock.now_s() if now_s is None else _finite_time(now_s, "now_s")

    def arm_refusal(self, now_s: float | None = None) -> str | None:
        """Why arm() would be refused now, or None if it would be accepted."""
        with self._lock:
            now = self._now(now_s)
            self._check_armed_locked(now)
            return self._arm_refusal_locked(now)

    def arm(self, now_s: float | None = None) -> InterlockDecision:
        """Arm for laser_config.arm_timeout_s if every condition holds."""
        with self._lock:
            now = self._now(now_s)
            self._check_armed_locked(now)
            reason = self._arm_refusal_locked(now)
            if reason is not None:
                self._log(EventCode.laser_arm_refused, f"laser arm refused: {reason}", reason=reason)
                return InterlockDecision(False, reason)
            target_um, aim_um, _ = self._aimed_points_locked()
            self._armed_at_s = now
            expires_at_s = now + self._config.arm_timeout_s
            self._log(
                EventCode.laser_armed,
                f"laser armed for {self._config.arm_timeout_s:.1f} s, target {_format_point(target_um)}",
                target_um=list(target_um),
                aim_um=list(aim_um),
                expires_at_s=expires_at_s,
            )
            return InterlockDecision(True, None)

    def fire(self, now_s: float | None = None) -> InterlockDecision:
        """Permit exactly one pulse now and disarm; the engine fires the laser only when this is accepted."""
        with self._lock:
            now = self._now(now_s)
            self._check_armed_locked(now)
            reason = (
                "not armed: arm first (one pulse per arming)"
                if self._armed_at_s is None
                else self._conditions_refusal_locked(now)
            )
            if reason is not None:
                self._log(EventCode.laser_fire_refused, f"laser fire refused: {reason}", reason=reason)
                self._disarm_locked(reason)
                return InterlockDecision(False, reason)
            target_um, aim_um, measured_um = self._aimed_points_locked()
            self._armed_at_s = None
            self._pulses_permitted += 1
            self._log(
                EventCode.laser_fire_permitted,
                f"laser fire permitted: one {self._config.pulse_ms:.0f} ms pulse at "
                f"{self._config.power_w:.1f} W, target {_format_point(target_um)}",
                target_um=list(target_um),
                aim_um=list(aim_um),
                measured_tip_um=list(measured_um),
                distance_um=self._distance_um,
                pulse_ms=self._config.pulse_ms,
                power_w=self._config.power_w,
            )
            return InterlockDecision(True, None)

    def disarm(self, reason: str = "operator") -> bool:
        """Disarm if armed; returns whether it was armed."""
        with self._lock:
            return self._disarm_locked(reason)

    def estop(self) -> None:
        """E-stop: disarm at once and latch until reset()."""
        self._latch("estop")

    def fault(self, cause: str) -> None:
        """Instrument fault: disarm at once and latch until reset()."""
        self._latch(f"fault: {cause}")

    def reset(self) -> None:
        """Clear the latch (the state machine's reset); arming still needs every condition afresh."""
        with self._lock:
            if self._latched_by is not None:
                self._log(
                    EventCode.laser_interlock_reset,
                    f"laser interlock reset (was latched by {self._latched_by})",
                    latched_by=self._latched_by,
                )
                self._latched_by = None

    def tick(self, now_s: float | None = None) -> None:
        """Evaluate expiry and staleness now (called every control cycle so the expiry event is on time)."""
        with self._lock:
            self._check_armed_locked(self._now(now_s))

    # -- reading --------------------------------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        with self._lock:
            self._check_armed_locked(self._clock.now_s())
            return self._armed_at_s is not None

    @property
    def pulses_permitted(self) -> int:
        return self._pulses_permitted

    @property
    def latched_by(self) -> str | None:
        return self._latched_by

    def remaining_arm_s(self, now_s: float | None = None) -> float:
        """Seconds until the arming expires (0 when not armed), for the UI's countdown."""
        with self._lock:
            now = self._now(now_s)
            self._check_armed_locked(now)
            return self._remaining_locked(now)

    def snapshot(self, now_s: float | None = None) -> InterlockStatus:
        """Everything the UI shows about the laser now (expiry and staleness evaluated first)."""
        with self._lock:
            now = self._now(now_s)
            self._check_armed_locked(now)
            return InterlockStatus(
                armed=self._armed_at_s is not None,
                remaining_arm_s=self._remaining_locked(now),
                arm_timeout_s=self._config.arm_timeout_s,
                arm_refusal=self._arm_refusal_locked(now),
                target_um=self._target_um,
                aim_um=self._aim_um,
                measured_tip_um=self._measured_um,
                distance_um=self._distance_um,
                settle_tolerance_um=self._settle_tolerance_um,
                settled_for_s=self._settled_for_s(),
                settle_time_s=self._settle_time_s,
                position_age_s=self._position_age_s(now),
                hardware_enable_ok=self._hardware_enable_ok,
                scanning=self._scanning,
                moving=self._moving,
                latched_by=self._latched_by,
                pulses_permitted=self._pulses_permitted,
            )

    # -- internals (lock held) ------------------------------------------------------------------------------------

    def _log(self, code: EventCode, message: str, **details: JsonValue) -> None:
        self._events.append(code, message, **details)

    def _latch(self, cause: str) -> None:
        with self._lock:
            self._disarm_locked(cause)
            if self._latched_by is None:
                self._latched_by = cause
                self._log(EventCode.laser_interlock_latched, f"laser interlock latched by {cause}", latched_by=cause)

    def _disarm_locked(self, reason: str) -> bool:
        if self._armed_at_s is None:
            return False
        self._armed_at_s = None
        self._log(EventCode.laser_disarmed, f"laser disarmed: {reason}", reason=reason)
        return True

    def _remaining_locked(self, now: float) -> float:
        if self._armed_at_s is None:
            return 0.0
        return max(0.0, self._armed_at_s + self._config.arm_timeout_s - now)

    def _position_age_s(self, now: float) -> float | None:
        return None if self._measured_t_s is None else max(0.0, now - self._measured_t_s)

    def _settled_for_s(self) -> float:
        if self._within_since_s is None or self._measured_t_s is None:
            return 0.0
        return self._measured_t_s - self._within_since_s

    def _check_armed_locked(self, now: float) -> None:
        if self._armed_at_s is None:
            return
        expires_at_s = self._armed_at_s + self._config.arm_timeout_s
        if now >= expires_at_s - _TIME_SLACK_S:
            self._armed_at_s = None
            self._log(
                EventCode.laser_arm_expired,
                f"laser arming expired after {self._config.arm_timeout_s:.1f} s",
                expired_at_s=expires_at_s,
            )
            return
        age_s = self._position_age_s(now)
        if age_s is not None and age_s > self._position_timeout_s:
            self._disarm_locked(
                f"tip position reading is stale ({age_s:.3f} s old, limit {self._position_timeout_s:.3f} s)"
            )

    def _aimed_points_locked(self) -> tuple[Point, Point, Point]:
        """The target, its aim point and the measured tip: all known whenever the conditions for arming hold."""
        if self._target_um is None or self._aim_um is None or self._measured_um is None:
            raise RuntimeError("the laser conditions held without a target and a tip reading")
        return self._target_um, self._aim_um, self._measured_um

    def _arm_refusal_locked(self, now: float) -> str | None:
        if self._armed_at_s is not None:
            return f"already armed ({self._remaining_locked(now):.1f} s left)"
        return self._conditions_refusal_locked(now)

    def _conditions_refusal_locked(self, now: float) -> str | None:
        """The first condition for arming (and firing) that does not hold, in the order an operator fixes them."""
        if self._latched_by is not None:
            return f"interlock latched by {self._latched_by}: reset first"
        if not self._hardware_enable_ok:
            return "hardware enable input is open"
        if self._scanning:
            return "a scan is running"
        if self._moving:
            return "the probe is moving"
        if self._aim_um is None:
            return "no target set"
        age_s = self._position_age_s(now)
        if age_s is None:
            return "no probe tip reading yet"
        if age_s > self._position_timeout_s:
            return f"tip position reading is stale ({age_s:.3f} s old, limit {self._position_timeout_s:.3f} s)"
        if self._distance_um is None:
            return "no probe tip reading since the target was set"
        if self._distance_um > self._settle_tolerance_um:
            return (
                f"probe tip is {self._distance_um:.1f} um from the aim point {_format_point(self._aim_um)} "
                f"(tolerance {self._settle_tolerance_um:.1f} um)"
            )
        settled_for_s = self._settled_for_s()
        if settled_for_s < self._settle_time_s - _TIME_SLACK_S:
            return f"probe tip not settled: {settled_for_s:.3f} s of the {self._settle_time_s:.3f} s needed"
        return None
