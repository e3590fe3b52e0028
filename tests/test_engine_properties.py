"""Property-based, stateful tests of the engine (hypothesis): random sequences of commands, driver faults, stale and
frozen readings, a stalling motor, a camera that stops, the laser's enable input opening and time passing, on fake
devices (tests.fake_devices) and a VirtualClock.

The invariants are checked after every step from what the test itself recorded and what the devices saw, never by
asking the engine's own interlock whether it was right:
- the laser fires (the device's fire(), a laser.pulse event) only when every interlock condition held at that moment:
  armed by an accepted arm_laser less than the arming time before, at most once per arming; the enable input closed
  ever since the arming; no e-stop or fault since the last reset; the tip still (the same set-point for the settle
  time), the motors powered and really where the set-values put them (whatever a stalled motor's or a frozen
  readback's reading says), no motor fault reported and no stale readback since the arming; no scan running; the
  aim confirmed (laser.aimed) after the last target was set;
- every refused command comes with a non-empty reason, and so does every command.refused event;
- no transient state (homing, calibrating, scanning, moving_to_target, firing) lasts longer than the deadline the
  README's formula gives for the longest thing it can be asked to do (engine.deadlines: factor x planned +
  allowance, planned from the workspace's diagonal, the routine's frames or legs, the plan, the pulse);
- e-stop always leads to estop with the laser latched off (the device and the interlock), nothing armed, and the
  set-point held from then on.

Random sequences of single commands reach a pulse after a hazard only now and then, so a second, plain hypothesis
test asks for a pulse after every hazard between arming and firing at delays around the readback's period.

The engine has no clients (the console server's lease has): a client that disconnects is a command that never comes,
which the sequences include. Bounded in time: a fixed number of examples and steps, derandomized and without the
example database, so that CI runs the same sequences every time (EXAMPLES, STEPS, PULSE_EXAMPLES below).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from engine.engine_settings import EngineSettings
from engine.events import EventCode
from engine.instrument_state import COMPLETES_TO, Decision, InstrumentState
from engine.trajectory import ScanPlan, parse_plan
from fake_devices import DeviceFailure, bundle_images, fake_engine

S = InstrumentState

EXAMPLES = 30
STEPS = 30
PULSE_EXAMPLES = 25
CAMERA_FPS = 60.0
IMAGE_PX = 192
"""A small camera image and a fast engine (short settles, short calibration legs), so that a step costs milliseconds."""

FAST = EngineSettings(
    approach_speed_um_s=2000.0,
    settle_s=0.05,
    background_frames=4,
    calibration_scan_um=60.0,
    calibration_scan_speed_um_s=600.0,
)
PLANS: list[ScanPlan] = [
    parse_plan({"pattern": "spiral", "diameter_um": 120.0, "speed_um_s": 1000.0}),
    parse_plan({"pattern": "spiral", "diameter_um": 150.0, "centre_x_um": 300.0, "speed_um_s": 1500.0}),
    parse_plan({"pattern": "linear", "length_um": 200.0, "angle_deg": 30.0, "speed_um_s": 1000.0}),
]
TARGET_OFFSETS_UM = [(0.0, 0.0), (15.0, -10.0), (200.0, 0.0), (-400.0, 300.0), (3000.0, 0.0)]
"""Targets relative to the point under the fibre: there already, close, a move away, farther, out of reach."""
TICK_S = 0.001


def _move_s(distance_um: float, speed_um_s: float) -> float:
    return 1.875 * distance_um / speed_um_s


COMMANDS: dict[str, Callable[[EngineStateMachine], Decision]] = {
    "connect": lambda m: m._decided(m.engine.connect(source="prop")),
    "disconnect": lambda m: m._decided(m.engine.disconnect(source="prop")),
    "power_on": lambda m: m._decided(m.engine.power_on(source="prop")),
    "power_off": lambda m: m._decided(m.engine.power_off(source="prop")),
    "home": lambda m: m._decided(m.engine.home(source="prop")),
    "phi": lambda m: m._decided(m.engine.calibrate_phi(source="prop")),
    "scan 0": lambda m: m.start_scan(PLANS[0]),
    "scan 1": lambda m: m.start_scan(PLANS[1]),
    "scan 2": lambda m: m.start_scan(PLANS[2]),
    "set_target under the fibre": lambda m: m.set_target_at(TARGET_OFFSETS_UM[0]),
    "set_target close": lambda m: m.set_target_at(TARGET_OFFSETS_UM[1]),
    "set_target a move away": lambda m: m.set_target_at(TARGET_OFFSETS_UM[2]),
    "set_target farther": lambda m: m.set_target_at(TARGET_OFFSETS_UM[3]),
    "set_target out of reach": lambda m: m.set_target_at(TARGET_OFFSETS_UM[4]),
    "pause": lambda m: m._decided(m.engine.pause(source="prop")),
    "resume": lambda m: m._decided(m.engine.resume(source="prop")),
    "stop_scan": lambda m: m._decided(m.engine.stop_scan(source="prop")),
    "abort": lambda m: m._decided(m.engine.abort_scan(source="prop")),
    "move_to_target": lambda m: m._decided(m.engine.move_to_target(source="prop")),
    "arm": lambda m: m._decided(m.engine.arm_laser(source="prop")),
    "fire": lambda m: m._decided(m.engine.fire_laser(source="prop")),
    "disarm": lambda m: m._decided(m.engine.disarm_laser(source="prop")),
    "reset": lambda m: m._decided(m.engine.reset(source="prop")),
}
"""Every command but the darkfield (which needs the probe off the tissue: a rule of its own), with the arguments
the test chooses from."""


def _report_motor_fault(m: EngineStateMachine) -> None:
    m.rig.motors.report_fault("node 1 (x axis): EMCY 0x8611 following error")
    m._readback_broken()


def _stale_readback(m: EngineStateMachine) -> None:
    m.rig.motors.stale_with = "node 2 (y axis): no position readback for 25 ms"
    m._readback_broken()


FAULTS: dict[str, Callable[[EngineStateMachine], None]] = {
    "camera raises": lambda m: setattr(m.rig.camera, "fail_with", "camera unplugged"),
    "camera stops delivering": lambda m: setattr(m.rig.camera, "paused", True),
    "analog output raises": lambda m: setattr(m.rig.analog_out, "fail_with", "DAQ not responding"),
    "motor reports a fault": _report_motor_fault,
    "readback goes stale": _stale_readback,
    "readback freezes": lambda m: m._freeze_readback(),
    "motor stalls": lambda m: setattr(m.rig.motors, "stalled", True),
    "enable input opens": lambda m: m._open_enable_input(),
    "enable input unreadable": lambda m: setattr(m.rig.laser, "enable_fails_with", "enable input unreadable"),
    "laser watchdog latches": lambda m: setattr(
        m.rig.laser, "watchdog_latch", "the trigger's watchdog expired: no keep-alive for 100 ms"
    ),
    "pulse cut short": lambda m: setattr(m.rig.laser, "pulses_cut_short", m.rig.laser.pulses_cut_short + 1),
    "laser fire raises": lambda m: setattr(m.rig.laser, "fail_with", "laser controller not answering"),
}


FIRE_HAZARDS = [
    "enable input opens",
    "enable input unreadable",
    "motor reports a fault",
    "readback goes stale",
    "readback freezes",
    "motor stalls",
    "laser watchdog latches",
]
"""What may happen between arming and the pulse: each must stop the pulse (or, for a still tip, not matter)."""


class EngineStateMachine(RuleBasedStateMachine):
    """One engine on fake devices per example; rules are commands, device faults and time."""

    def __init__(self) -> None:
        super().__init__()
        self.rig = fake_engine(pixels=np.full((IMAGE_PX, IMAGE_PX), 128, np.uint8), fps=CAMERA_FPS, settings=FAST)
        self.engine = self.rig.engine
        self.darkfield, self.tissue = bundle_images(self.rig.camera.shape_px)
        self.rig.camera.show(self.tissue)
        config = self.engine.config
        self.settings = self.engine.settings
        self.deg_per_v = config.actuator.deg_per_v
        self.latched = False
        """The test's own model: an e-stop or a fault was seen since the last accepted reset."""
        self.armed_at_s: float | None = None
        self.fires_since_arm = 0
        self.target_set_at_s: float | None = None
        self.enable_opened_at_s: list[float] = []
        self.readback_broken_at_s: list[float] = []
        """When a motor reported a fault or the readback went stale (the tip is then not known)."""
        self.estop_at_s: float | None = None
        self.visit: tuple[InstrumentState, float] = (S.disconnected, 0.0)
        self.visit_bound_s = 0.0
        self.events_seen = 0
        self.fire_violations: list[str] = []
        self.rig.laser.fire = self._recording_fire(self.rig.laser.fire)  # type: ignore[method-assign]
        hx, hy = config.workspace.half_width_x_um, config.workspace.half_width_y_um
        self.diagonal_um = math.hypot(2 * hx, 2 * hy)
        self.fps = config.active_probe.fps

    # ---------------------------------------------------------------------------------------------- the oracle

    def _limit_s(self, planned_s: float) -> float:
        """The engine's deadline for planned_s and the grace after it (engine.deadlines)."""
        s = self.settings
        return s.deadline_planned_factor * planned_s + s.deadline_allowance_s + s.deadline_grace_s

    def _bound_s(self, state: InstrumentState) -> float:
        """The longest a visit to a transient state may last: the deadline of the longest thing it may be asked."""
        s = self.settings
        far_move_s = _move_s(self.diagonal_um, s.approach_speed_um_s) + s.settle_s
        if state is S.homing:
            return self._limit_s(far_move_s)
        if state is S.moving_to_target:
            return self._limit_s(far_move_s + s.target_iterations * (s.settle_s + 1.0 / self.fps))
        if state is S.firing:
            return self._limit_s(self.engine.config.laser.pulse_ms / 1000.0)
        if state is S.calibrating:
            legs = 3 * s.calibration_directions
            leg_s = _move_s(self.diagonal_um, s.calibration_scan_speed_um_s) + s.settle_s
            return max(self._limit_s(s.background_frames / self.fps), legs * self._limit_s(leg_s))
        assert state is S.scanning
        slowest = max(self.engine.validate_plan(plan).duration_s for plan in PLANS) / 0.05  # the pacer's floor
        return self._limit_s(far_move_s) + self._limit_s(slowest)

    def _recording_fire(self, fire):
        """The laser device's fire(), checked against the conditions the test recorded before it is passed on."""

        def checked_fire(t_s: float) -> None:
            try:
                self._check_fire_conditions(t_s)
            except AssertionError as violation:
                # The engine turns anything its laser raises into a fault: the violation is kept for the invariant.
                self.fire_violations.append(f"at {t_s:.3f} s: {violation}")
                raise DeviceFailure("the test's oracle refused this pulse") from None
            fire(t_s)
            self.fires_since_arm += 1

        return checked_fire

    def _check_fire_conditions(self, t_s: float) -> None:
        rig, engine = self.rig, self.engine
        assert engine.state.current is S.firing
        assert self.armed_at_s is not None, "fired without an accepted arm"
        assert self.fires_since_arm == 0, "a second pulse on one arming"
        assert t_s - self.armed_at_s < engine.config.laser.arm_timeout_s, "fired after the arming expired"
        assert rig.laser.enable_ok and not any(t >= self.armed_at_s for t in self.enable_opened_at_s), (
            "fired with the enable input opened since the arming"
        )
        assert not self.latched and rig.laser.latched_by is None, "fired while latched off by an e-stop or fault"
        motors = rig.motors
        assert motors.powered and not motors.in_fault, "fired with the motors off or in fault"
        assert motors.stale_with is None, "fired on a stale readback"
        assert not any(t >= self.armed_at_s for t in self.readback_broken_at_s), (
            "fired after a motor fault or a stale readback since the arming"
        )
        # Where the tip really is (a stalled motor or a frozen readback may say otherwise): at the set-point.
        assert np.allclose(motors.axes_deg, np.array(rig.analog_out.last_v) * self.deg_per_v, atol=1e-9)
        still = rig.analog_out.writes_after(t_s - engine.interlock.snapshot().settle_time_s)
        assert len(still) > 0 and np.all(still[:, 1:] == still[-1, 1:]), "fired while the tip was moving"
        scan = engine.current_scan
        assert scan is None or scan.finished, "fired during a scan"
        aimed = engine.events.events(codes=[EventCode.laser_aimed])
        assert self.target_set_at_s is not None and aimed and aimed[-1].t_s >= self.target_set_at_s
        assert aimed[-1].t_s <= self.armed_at_s, "armed before the aim was confirmed"

    # ------------------------------------------------------------------------------------------------- helpers

    def _decided(self, decision: Decision) -> Decision:
        if not decision.accepted:
            assert decision.reason, f"a refusal without a reason: {decision}"
        return decision

    def _now(self) -> float:
        return self.rig.clock.now_s()

    def _advance(self, duration_s: float) -> None:
        """Advance a tick at a time, checking the transient state's bound at every tick."""
        end_s = self._now() + duration_s
        while self._now() < end_s - 1e-9:
            self.engine.advance(min(TICK_S * 10, end_s - self._now()))
            self._follow_visits()

    def _follow_visits(self) -> None:
        """Each state change since the last look: the visit it ends must have kept within its bound."""
        events = self.engine.events.events(codes=[EventCode.state_changed])
        for change in events[self.events_seen :]:
            self._end_visit(change.t_s)
            self.visit = (S(change.details["to_state"]), change.t_s)
            if self.visit[0] in COMPLETES_TO:
                self.visit_bound_s = self._bound_s(self.visit[0])
            if self.visit[0] in (S.fault, S.estop):
                self.latched = True
            if self.visit[0] is S.estop:
                self.estop_at_s = change.t_s
        self.events_seen = len(events)
        self._end_visit(self._now())

    def _end_visit(self, t_s: float) -> None:
        state, since_s = self.visit
        if state in COMPLETES_TO:
            assert t_s - since_s <= self.visit_bound_s + 2 * TICK_S, (
                f"{state.value} lasted {t_s - since_s:.3f} s, beyond its deadline {self.visit_bound_s:.3f} s"
            )

    def _under_the_fibre_um(self) -> tuple[float, float] | None:
        estimate = self.engine.estimate
        if estimate is None or self.engine.calibration is None:
            return None
        laser = self.engine.config.laser
        x_um, y_um = estimate.position_um
        return x_um + laser.offset_x_um, y_um + laser.offset_y_um

    # --------------------------------------------------------------------------------------------------- rules

    @initialize(
        start=st.sampled_from(["fire", "armed", "tracking", "fire", "disconnected"]),
        meanwhile=st.sampled_from([None, *FIRE_HAZARDS]),
        wait_s=st.sampled_from([0.001, 0.01, 0.1]),
    )
    def start_from(self, start: str, meanwhile: str | None, wait_s: float) -> None:
        """Examples start from a pulse asked for after arming, perhaps a device fault and wait_s; from the laser
        armed the same way; from a ready instrument tracking with its calibration loaded; or from power-up. The
        laser's starts come first and twice: hypothesis favours the first of a list, and the laser's invariant needs
        sequences that reach arming, which random single commands seldom do."""
        if start != "disconnected":
            self.rig.bring_to_ready()
            self.install_calibration()
            self._advance(0.05)  # a first estimate
        if start in ("fire", "armed"):
            self.aim_where_the_fibre_is(start, meanwhile, wait_s)
        self._follow_visits()

    @rule(name=st.sampled_from(sorted(COMMANDS)))
    def any_command(self, name: str) -> None:
        """Any command in whatever state the instrument is in: most are refused, each with its reason."""
        decision = COMMANDS[name](self)
        if decision.accepted and name == "arm":
            self._armed()
        if decision.accepted and name == "reset":
            self._reset()

    @rule()
    def bring_up(self) -> None:
        """The devices repaired, reset if needed, connect, power on: the way back to ready (from wherever)."""
        self.heal()
        engine = self.engine
        if engine.state.current not in (S.disconnected, S.idle, S.fault, S.estop):
            return
        if engine.state.current in (S.fault, S.estop) and self._decided(engine.reset(source="prop")).accepted:
            self._reset()
        if engine.state.current is S.disconnected:
            self._decided(engine.connect(source="prop"))
        if engine.state.current is S.idle:
            self._decided(engine.power_on(source="prop"))
        self._advance(0.3)

    @rule()
    def install_calibration(self) -> None:
        """What a loaded calibration file gives: the bundle's darkfield and phi (the camera shows tissue)."""
        if self.engine.calibration is None:
            self.rig.calibrate()
            self.rig.camera.show(self.tissue)

    @rule()
    def capture_darkfield(self) -> None:
        """The operator lifts the probe off the tissue for the darkfield, and puts it back once it has ended."""
        self.rig.camera.show(self.darkfield)
        if self._decided(self.engine.capture_background(source="prop")).accepted:
            limit_s = self._limit_s(self.settings.background_frames / self.fps)
            end_s = self._now() + limit_s + 0.01
            while self.engine.state.current is S.calibrating and self._now() < end_s:
                self._advance(0.01)
        self.rig.camera.show(self.tissue)

    def set_target_at(self, offset_um: tuple[float, float]) -> Decision:
        """A target offset_um from the point under the fibre (from the origin before there is an estimate)."""
        under = self._under_the_fibre_um() or (0.0, 0.0)
        decision = self._decided(
            self.engine.set_target(under[0] + offset_um[0], under[1] + offset_um[1], source="prop")
        )
        if decision.accepted:
            self.target_set_at_s = self._now()
        return decision

    def start_scan(self, plan: ScanPlan) -> Decision:
        decision, record = self.engine.start_scan(plan, source="prop")
        assert (record is not None) == decision.accepted
        return self._decided(decision)

    @rule(
        then=st.sampled_from(["fire", "armed", "fire", "aim", "fire"]),
        meanwhile=st.sampled_from([None, None, None, *FIRE_HAZARDS]),
        wait_s=st.sampled_from([0.001, 0.01, 0.1]),
    )
    def aim_where_the_fibre_is(self, then: str, meanwhile: str | None, wait_s: float) -> None:
        """The surgeon's aim at the point under the fibre, then (perhaps) arming and, after wait_s and perhaps a
        device fault, a pulse, in one step: random sequences of single commands seldom reach arming."""
        under = self._under_the_fibre_um()
        if under is None or self.engine.state.current is not S.ready:
            return
        if not self._decided(self.engine.set_target(*under, source="prop")).accepted:
            return
        self.target_set_at_s = self._now()
        if not self._decided(self.engine.move_to_target(source="prop")).accepted:
            return
        self._advance(0.35)
        if then == "aim" or not self._decided(self.engine.arm_laser(source="prop")).accepted:
            return
        self._armed()
        if meanwhile is not None:
            FAULTS[meanwhile](self)
        self._advance(wait_s)
        if then == "fire":
            self._decided(self.engine.fire_laser(source="prop"))

    @rule()
    def fire(self) -> None:
        """A pulse asked for at any moment (any_command asks for one too, among the others)."""
        self._decided(self.engine.fire_laser(source="prop"))

    @rule()
    def estop(self) -> None:
        decision = self.engine.estop(source="prop")
        assert decision.accepted
        self._follow_visits()
        assert self.engine.state.current is S.estop

    @rule(duration_s=st.sampled_from([0.001, 0.02, 0.1, 0.4]))
    def advance(self, duration_s: float) -> None:
        self._advance(duration_s)

    @rule(fault=st.sampled_from(sorted(FAULTS) + FIRE_HAZARDS))
    def inject(self, fault: str) -> None:
        """A driver fault, a stale or frozen readback, a stall, a stopped camera, the enable input opening (those
        that bear on a pulse twice as often)."""
        FAULTS[fault](self)

    @rule()
    def heal(self) -> None:
        """Every device works again (the fault it caused stays until reset)."""
        rig = self.rig
        rig.camera.fail_with = None
        rig.camera.paused = False
        rig.analog_out.fail_with = None
        rig.motors.stale_with = None
        rig.motors.readback_deg = None
        rig.motors.stalled = False
        rig.laser.fail_with = None
        rig.laser.enable_fails_with = None
        if not rig.laser.enable_ok:
            rig.laser.enable_ok = True

    def _armed(self) -> None:
        self.armed_at_s = self._now()
        self.fires_since_arm = 0

    def _reset(self) -> None:
        self.latched = False
        self.estop_at_s = None
        self._follow_visits()

    def _freeze_readback(self) -> None:
        """The readback keeps coming but no longer changes (a stalled readback)."""
        motors = self.rig.motors
        try:
            motors.readback_deg = motors.measured_deg()
        except DeviceFailure:
            self._readback_broken()  # the read took a fault report the engine will not see

    def _readback_broken(self) -> None:
        self.readback_broken_at_s.append(self._now())

    def _open_enable_input(self) -> None:
        self.rig.laser.enable_ok = False
        self.enable_opened_at_s.append(self._now())

    def teardown(self) -> None:
        """What the example reached, for `pytest --hypothesis-show-statistics` (the README's figures)."""
        events = self.engine.events
        reached = {event.details["to_state"] for event in events.events(codes=[EventCode.state_changed])}
        for state in sorted(reached):
            event(f"reached {state}")
        if self.rig.laser.fired_at_s:
            event("fired the laser")
        for fault in events.events(codes=[EventCode.fault_entered]):
            event(f"fault: {str(fault.details['cause']).split(':')[0]}")

    # ---------------------------------------------------------------------------------------------- invariants

    @invariant()
    def refusals_have_reasons(self) -> None:
        for refusal in self.engine.events.events(codes=[EventCode.command_refused]):
            reason = refusal.details.get("reason", refusal.message)
            assert isinstance(reason, str) and reason.strip() and refusal.message.strip()

    @invariant()
    def the_laser_fired_only_with_every_condition_held(self) -> None:
        assert not self.fire_violations, self.fire_violations

    @invariant()
    def pulses_only_from_the_checked_device_call(self) -> None:
        pulses = self.engine.events.events(codes=[EventCode.laser_pulse])
        assert len(pulses) == len(self.rig.laser.fired_at_s)
        assert [event.t_s for event in pulses] == self.rig.laser.fired_at_s

    @invariant()
    def no_transient_state_outlives_its_deadline(self) -> None:
        self._follow_visits()

    @invariant()
    def estop_holds_with_the_laser_off(self) -> None:
        engine, rig = self.engine, self.rig
        if engine.state.current is not S.estop:
            return
        assert self.estop_at_s is not None
        assert rig.laser.latched_by is not None and engine.interlock.latched_by is not None
        assert not engine.interlock.armed
        held = rig.analog_out.writes_after(self.estop_at_s)
        assert len(held) == 0 or np.all(held[:, 1:] == held[0, 1:]), "the set-point moved after the e-stop"


EngineStateMachine.TestCase.settings = settings(
    max_examples=EXAMPLES,
    stateful_step_count=STEPS,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
test_engine_state_machine = EngineStateMachine.TestCase


@settings(max_examples=PULSE_EXAMPLES, deadline=None, derandomize=True, database=None)
@given(
    meanwhile=st.sampled_from([None, *FIRE_HAZARDS]),
    wait_s=st.sampled_from([0.001, 0.002, 0.004, 0.01, 0.1]),
)
def test_a_pulse_asked_for_after_any_hazard_fires_only_with_every_condition_held(
    meanwhile: str | None, wait_s: float
) -> None:
    """The laser's invariant on every hazard between arming and the pulse, at delays shorter and longer than the
    readback's period (5 ticks): the random sequences above meet these only now and then."""
    machine = EngineStateMachine()
    machine.start_from("fire", meanwhile, wait_s)
    machine.the_laser_fired_only_with_every_condition_held()
    machine.pulses_only_from_the_checked_device_call()
    machine.refusals_have_reasons()
    machine.no_transient_state_outlives_its_deadline()
    if meanwhile is None:
        assert machine.rig.laser.fired_at_s, machine.engine.events.events()[-5:]
