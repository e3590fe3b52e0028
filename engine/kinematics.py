r"""The instrument's kinematic model: analog volts <-> motor angles <-> cam point <-> probe tip.

The engine plans in the drive frame (um, origin at the workspace centre where 0 V puts the tip) but the motor
controllers take volts, so every setpoint passes through the inverse of this chain, and the simulator moves its tip
through the forward one. All functions take and return arrays of shape (..., 2) so a whole trajectory converts at once.

Chain
-----
1. volts -> motor output-shaft angle: theta = R * v, R = 2.34375 deg/V (ActuatorConfig.deg_per_v, the paper's R).
2. motor angles -> cam point P(x, y): the cam-roller mechanism below. P is the tube's centre at the cam (distance a
   from the clamp), relative to the tube's unloaded axis, in the drive orientation (x right, y down).
3. cam point -> tip: the paper's beam formulas, implemented literally: I = pi/64 (OD^4 - ID^4), the load at the cam
   point P = 6 E I r_p / (2 a^3), the tip deflection delta = P a^2 (3 S_l - a) / (6 E I), x_t = delta sin(theta_p),
   y_t = delta cos(theta_p) with theta_p = atan2(x, y). delta / r_p = (3 S_l - a) / (2 a) = 2.4 for a = 30 mm: the beam
   is linear and isotropic; every non-linearity of the instrument comes from the cam and its levers.

Cam-roller mechanism (the paper describes it only qualitatively; this is the geometry the model assumes)
---------------------------------------------------------------------------------------------------------
Cross-section at the cam point, seen from the clamp (x right, y down)::

                          lever 2 (horizontal at 0 V)
        pivot 2  o=========================(B2)        B2 presses the upper flank down (+y)
                                  ___________:___
                                 |  upper flank   \  <- apex of the V (90 deg), pointing at the unloaded axis
                                 |                 |
                                 |       P         |:(B1)   B1 presses the right flank left (-x)
                                 |   tube + cam    |  ||
                                 |          right  |  ||    lever 1 (vertical at 0 V)
                                 |__________flank__|  ||
                                                      o  pivot 1

        unloaded tube axis: beyond the upper-right corner, where the tip would sit at (+2000, -2000) um
        mechanical stops:   tip x = -2000 um (left) and y = +2000 um (bottom)

- The V-profiled cam welded to the tube has two working flanks meeting at a 90 degree apex that points up and to the
  right, towards the tube's unloaded position. The tube is clamped so that unloaded it sits beyond the upper-right
  corner of the workspace: it is always deflected, and its elastic load presses the flanks into the two bearings (no
  backlash).
- Each lever of length L (ActuatorConfig.lever_length_mm) sits on a motor output shaft; at 0 V it is perpendicular to
  the flank normal, so its bearing moves along x (lever 1) or y (lever 2) and the slope is the largest there. Angles
  count from that position; theta > 0 moves the tip towards +x (lever 1) and +y (lever 2).
- The flanks are crowned with a large radius rho (ActuatorConfig.cam_crown_radius_mm) so a bearing never edge-loads
  on a slightly tilted flank. The bearing centre therefore keeps the distance rho + r_b from the crown's centre of
  curvature, which makes each axis' contact equation a circle-circle constraint (closed form both ways).
- At 0 V each bearing touches the apex of its crown, so the Jacobian at the workspace centre is exactly diagonal:
  dP/dtheta = L per radian on both axes. L = 6.7634485 mm gives 664 um/V at the tip (664 / (2.4 R pi/180)).

Where the response departs from the linear 664 um/V map
- Lever arc: the bearing moves L sin(theta) instead of L theta; at the edge of the linear workspace (+-2.79 V,
  +-6.5 deg) that is a 4.0 um shortfall at the tip.
- Bearings sliding on the crowned flanks: moving the cam along y slides bearing 1 along its flank, whose crown recedes
  by dy^2 / (2 (rho + r_b)): cross-coupling of up to 1.6 um at the corners of the linear workspace (rho = 500 mm).
  Over the whole 3.7 x 3.7 mm linear workspace the tip departs from 664 um/V * volts by at most 5.6 um per axis
  (7.4 um as a distance, at the lower-left corner); the inverse compensates all of it exactly.
- Edges of the reachable workspace, per axis: towards +x / -y the cam follows its retreating bearing until the tube
  reaches its unloaded position along that axis; there the contact load has faded to nothing and the lever lifts
  off: the response flattens and then stops. Towards -x / +y the cam runs into the mechanical stop (a compliant
  bumper). Both transitions are modelled as a C1 quadratic blend of half width WorkspaceConfig.edge_blend_um
  (tip units, 100 um): the cam follows its bearing exactly until the bearing alone would put the tip at
  reach - blend, then flattens smoothly and is flat from reach + blend on, the tip resting at +-reach. A hard
  min/max would put a kink in the response that defeats Newton-type fits and derivative-based control.
  The reachable workspace is the 4.0 x 4.0 mm square (16 mm^2) |x|, |y| <= WorkspaceConfig.reachable_half_width_um
  (2000 um), a little larger than the 3.7 x 3.7 mm (13.7 mm^2) linear workspace inside it.

Inverse contract
    The inverse is closed form: beam inverse, then the blend inverse, then the lever angle that puts each bearing on
    its contact circle about the crown's centre of curvature. A target outside the reachable workspace, or one that
    needs more than ActuatorConfig.v_limit_v, raises UnreachableError naming the first offending point and the limit
    it breaks; reachable() tells which points are safe without raising. The engine clamps its commands to the linear
    workspace, so in operation this error means a bug upstream, and a NaN must never reach an analog output.

Axial deviation
    The tip shortens axially as the beam bends: u = 1/2 integral_0^S_l w'(x)^2 dx over the point-load cantilever's
    elastic curve (w = P x^2 (3a - x) / (6EI) up to the cam, straight beyond), measured from the unloaded axis, which
    evaluates to u = 9/8 r_p^2 (S_l - 7a/15) / a^2. The tissue contact is set against the plane that best fits the tip
    over the linear workspace, so tip_axial_deviation_um() reports the distance from that least-squares plane:
    43.5 um at the corners of the linear workspace (the paper: < 50 um at the extremes).

Over 400 lines because the chain is one model: each stage's forward and inverse map and its derivation stay beside
each other, so the inversion the control loop relies on is read and changed in one place.
"""

from __future__ import annotations

import math
from typing import NoReturn

import numpy as np
from numpy.typing import ArrayLike

from engine.config import InstrumentConfig, second_moment_of_area_mm4

BEARING_RADIUS_UM = 1500.0
"""Radius of the tip bearings (a 3 mm miniature ball bearing)."""

CAM_FLANK_OFFSET_UM = 2500.0
"""From the tube axis to the apex of each cam flank's crown; with the bearing radius it places the lever pivots."""

_FIXED_POINT_TOLERANCE_UM = 1e-6
_FIXED_POINT_MAX_ITERATIONS = 20
_BOUNDARY_TOLERANCE_UM = 1e-9
_PLANE_FIT_NODES = 8


class UnreachableError(ValueError):
    """A target the mechanism cannot reach; the message names the first offending point and the limit it breaks."""


def _pairs(values: ArrayLike, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.ndim == 0 or array.shape[-1] != 2:
        raise ValueError(f"{name} must be an array of shape (..., 2), got shape {array.shape}")
    return array


def _point_label(index: tuple[int, ...]) -> str:
    if not index:
        return "point"
    return f"point {index[0]}" if len(index) == 1 else f"point {index}"


def _first(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.unravel_index(int(np.argmax(mask)), mask.shape))


class _EdgeBlend:
    """Per-axis clamp of the cam's travel to [lo, hi] with C1 quadratic blends of half width w about each bound.

    Inside [lo + w, hi - w] it is the identity; over [lo - w, lo + w] it bends as lo + (h - lo + w)^2 / (4 w), and it
    is flat at lo below (likewise at hi): the lift-off at the unloaded position and the compliant stop.
    """

    def __init__(self, lo: np.ndarray, hi: np.ndarray, w: float) -> None:
        self.lo, self.hi, self.w = lo, hi, w
        self._linear_lo, self._linear_hi = lo + w, hi - w

    def _lift(self, depth: np.ndarray) -> np.ndarray:
        """How far the blend moves a value that is depth past the start of a blend (0 before it)."""
        inside = np.minimum(np.maximum(depth, 0.0), 2.0 * self.w)
        return inside * inside / (4.0 * self.w) + np.maximum(depth, 2.0 * self.w) - 2.0 * self.w

    def clamp(self, h: np.ndarray) -> np.ndarray:
        if np.all((h >= self._linear_lo) & (h <= self._linear_hi)):
            return h
        return h + self._lift(self._linear_lo - h) - self._lift(h - self._linear_hi)

    def slope(self, h: np.ndarray) -> np.ndarray:
        depth_lo = np.minimum(np.maximum(self._linear_lo - h, 0.0), 2.0 * self.w)
        depth_hi = np.minimum(np.maximum(h - self._linear_hi, 0.0), 2.0 * self.w)
        return 1.0 - (depth_lo + depth_hi) / (2.0 * self.w)

    def unclamp(self, s: np.ndarray) -> np.ndarray:
        """Inverse of clamp for lo <= s <= hi (at a bound, the h where the response turns flat)."""
        near_lo = self.lo - self.w + 2.0 * np.sqrt(self.w * np.maximum(s - self.lo, 0.0))
        near_hi = self.hi + self.w - 2.0 * np.sqrt(self.w * np.maximum(self.hi - s, 0.0))
        return np.where(s < self._linear_lo, near_lo, np.where(s > self._linear_hi, near_hi, s))


class Kinematics:
    """Forward and inverse kinematics of one configured instrument (see the module docstring for the model)."""

    def __init__(self, config: InstrumentConfig) -> None:
        tube, actuator, workspace = config.tube, config.actuator, config.workspace
        self._deg_per_v = actuator.deg_per_v
        self._input_limit_v = actuator.voltage_range_v / 2.0
        self._v_limit_v = actuator.v_limit_v
        self._half_widths_um = np.array([workspace.half_width_x_um, workspace.half_width_y_um])

        self._e_i_n_mm2 = tube.elastic_modulus_gpa * 1e3 * second_moment_of_area_mm4(tube)
        self._a_mm = tube.cam_distance_mm
        self._s_mm = tube.length_mm
        self._tip_per_cam = float(np.linalg.norm(self._beam_tip_um(np.array([0.0, 1.0]))))

        reach_um = workspace.reachable_half_width_um
        self._reach_um = reach_um
        self._centre_beam_tip_um = np.array([-reach_um, reach_um])
        self._centre_cam_um = self._beam_cam_um(self._centre_beam_tip_um)
        span_cam_um = 2.0 * reach_um / self._tip_per_cam
        self._edges = _EdgeBlend(
            np.array([-span_cam_um, 0.0]), np.array([0.0, span_cam_um]), workspace.edge_blend_um / self._tip_per_cam
        )

        # The mechanism in per-lever coordinates: index i is lever i; "normal" is the lever's own axis (x for lever
        # 1, y for lever 2), "along" the direction along its flank (y for lever 1, x for lever 2).
        self._lever_um = actuator.lever_length_mm * 1e3
        self._contact_radius_um = actuator.cam_crown_radius_mm * 1e3 + BEARING_RADIUS_UM
        offset_um = CAM_FLANK_OFFSET_UM + BEARING_RADIUS_UM
        centre = self._centre_cam_um
        # Bearing 1 is on the +x side of its crown's centre of curvature, bearing 2 on the -y side.
        self._crown_side = np.array([-1.0, 1.0])
        self._crown_um = self._crown_side * (self._contact_radius_um - offset_um)
        self._pivot_normal_um = np.array([centre[0] + offset_um, centre[1] - offset_um])
        self._pivot_along_um = np.array([centre[1] + self._lever_um, centre[0] - self._lever_um])
        # Bearing i at angle theta: normal = pivot_normal + L sin(theta), along = pivot_along + lever_side L cos(theta).
        self._lever_side = np.array([-1.0, 1.0])
        # The inverse solves A sin(theta) + B cos(theta) = K; this sign makes A positive (A ~ +-(rho + r_b)).
        self._inverse_sign = -self._crown_side
        self._towards_rest = np.array([1.0, -1.0])

        self._plane = self._fit_tip_plane()

    @property
    def centre_cam_um(self) -> np.ndarray:
        """The cam point at 0 V, relative to the unloaded axis: the preload deflection."""
        return self._centre_cam_um.copy()

    # --- volts <-> motor angles -------------------------------------------------------------------------------

    def volts_to_motor_deg(self, volts: ArrayLike) -> np.ndarray:
        """Output-shaft angles the controllers position to; volts beyond the analog input range are refused."""
        v = _pairs(volts, "volts")
        if np.abs(v).max(initial=0.0) > self._input_limit_v:
            index = _first(np.abs(v) > self._input_limit_v)
            raise ValueError(
                f"volts {_point_label(index[:-1])}: v{index[-1] + 1} = {v[index]:.3f} V is outside the "
                f"analog input range +-{self._input_limit_v:g} V"
            )
        return v * self._deg_per_v

    def motor_deg_to_volts(self, motor_deg: ArrayLike) -> np.ndarray:
        return _pairs(motor_deg, "motor_deg") / self._deg_per_v

    # --- motor angles <-> cam point ---------------------------------------------------------------------------

    def _bearings_um(self, theta_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bearing-centre coordinates of both levers: (normal, along), each (..., 2) in per-lever coordinates."""
        normal = self._pivot_normal_um + self._lever_um * np.sin(theta_rad)
        along = self._pivot_along_um + self._lever_side * self._lever_um * np.cos(theta_rad)
        return normal, along

    def _contact_geometry(
        self, normal: np.ndarray, along: np.ndarray, cam_um: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where each bearing alone would put the cam along its axis (h, before the edge blends), given where the
        cam really is along the other axis. Also returns each bearing's offset along its flank from the crown's
        apex and the root of its contact constraint, from which the derivatives follow."""
        offset = along - cam_um[..., ::-1]
        root = np.sqrt(self._contact_radius_um**2 - offset * offset)
        return normal - self._crown_um + self._crown_side * root, offset, root

    def _solve_cam(self, theta_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The cam point for given lever angles, and the bearing coordinates.

        A fixed point, because each bearing's contact depends (weakly, through the crown) on where the cam sits
        along the other axis. The first guess puts each bearing on its crown's apex (off by offset^2 / (2 rho),
        about a micrometre); the coupling gain offset / rho is below 0.01, so each iteration gains two digits.
        """
        normal, along = self._bearings_um(theta_rad)
        cam = self._edges.clamp(normal - self._crown_um + self._crown_side * self._contact_radius_um)
        for _ in range(_FIXED_POINT_MAX_ITERATIONS):
            updated = self._edges.clamp(self._contact_geometry(normal, along, cam)[0])
            change = float(np.abs(updated - cam).max(initial=0.0))
            cam = updated
            if change < _FIXED_POINT_TOLERANCE_UM:
                break
        return cam, normal, along

    def motor_deg_to_cam_um(self, motor_deg: ArrayLike) -> np.ndarray:
        theta = np.radians(_pairs(motor_deg, "motor_deg"))
        return self._solve_cam(theta)[0]

    def in_contact(self, motor_deg: ArrayLike) -> np.ndarray:
        """(..., 2) bool: whether each lever's bearing touches the cam (False once it has lifted off at the
        upper / right edge; a lever pressing the cam into its stop stays in contact)."""
        theta = np.radians(_pairs(motor_deg, "motor_deg"))
        cam, normal, along = self._solve_cam(theta)
        h = self._contact_geometry(normal, along, cam)[0]
        return self._towards_rest * h < self._edges.w

    def _outside_cam_box(self, cam_um: np.ndarray) -> np.ndarray:
        return (cam_um < self._edges.lo - _BOUNDARY_TOLERANCE_UM) | (cam_um > self._edges.hi + _BOUNDARY_TOLERANCE_UM)

    def _motor_rad_for_cam(self, cam_um: np.ndarray) -> np.ndarray:
        """Closed-form inverse of the mechanism, for cam points inside the reachable box.

        Undo the edge blend to get h, then find the lever angle that puts the bearing on its contact circle (radius
        rho + r_b about the crown's centre): with d = pivot - crown centre, |d + bearing offset| = rho + r_b reduces to
        A sin(theta) + B cos(theta) = K, solved on the branch through theta = 0.
        """
        h = self._edges.unclamp(cam_um)
        d_normal = self._pivot_normal_um - (h + self._crown_um)
        d_along = self._pivot_along_um - cam_um[..., ::-1]
        lever = self._lever_um
        k = (self._contact_radius_um**2 - lever**2 - d_normal * d_normal - d_along * d_along) / (2.0 * lever)
        a = self._inverse_sign * d_normal
        b = self._inverse_sign * self._lever_side * d_along
        return np.arcsin(self._inverse_sign * k / np.hypot(a, b)) - np.arctan2(b, a)

    def cam_um_to_motor_deg(self, cam_um: ArrayLike) -> np.ndarray:
        """Lever angles that put the cam point at cam_um; UnreachableError outside the cam's travel."""
        cam = _pairs(cam_um, "cam_um")
        outside = self._outside_cam_box(cam)
        if outside.any():
            index = _first(outside)
            point, axis = index[:-1], index[-1]
            name = "xy"[axis]
            bounds = f"{self._edges.lo[axis]:.1f} <= {name} <= {self._edges.hi[axis]:.1f} um"
            raise UnreachableError(
                f"cam {_point_label(point)} (x={cam[point][0]:.1f} um, y={cam[point][1]:.1f} um) "
                f"is outside the cam's travel: {bounds}"
            )
        return np.degrees(self._motor_rad_for_cam(cam))

    # --- cam point <-> tip (the beam) ---------------------------------------------------------------------------

    def _beam_tip_um(self, cam_um: np.ndarray) -> np.ndarray:
        """The paper's formulas: tip deflection from the unloaded axis for cam deflection P(x, y)."""
        e_i = self._e_i_n_mm2
        a, s_l = self._a_mm, self._s_mm
        r_p_mm = np.hypot(cam_um[..., 0], cam_um[..., 1]) * 1e-3
        theta_p = np.arctan2(cam_um[..., 0], cam_um[..., 1])
        load_n = 6.0 * e_i * r_p_mm / (2.0 * a**3)
        delta_um = load_n * a**2 * (3.0 * s_l - a) / (6.0 * e_i) * 1e3
        return np.stack([delta_um * np.sin(theta_p), delta_um * np.cos(theta_p)], axis=-1)

    def _beam_cam_um(self, beam_tip_um: np.ndarray) -> np.ndarray:
        """Inverse of _beam_tip_um, formula by formula."""
        e_i = self._e_i_n_mm2
        a, s_l = self._a_mm, self._s_mm
        delta_mm = np.hypot(beam_tip_um[..., 0], beam_tip_um[..., 1]) * 1e-3
        theta_p = np.arctan2(beam_tip_um[..., 0], beam_tip_um[..., 1])
        load_n = delta_mm * 6.0 * e_i / (a**2 * (3.0 * s_l - a))
        r_p_um = load_n * 2.0 * a**3 / (6.0 * e_i) * 1e3
        return np.stack([r_p_um * np.sin(theta_p), r_p_um * np.cos(theta_p)], axis=-1)

    def cam_um_to_tip_um(self, cam_um: ArrayLike) -> np.ndarray:
        return self._beam_tip_um(_pairs(cam_um, "cam_um")) - self._centre_beam_tip_um

    def tip_um_to_cam_um(self, tip_um: ArrayLike) -> np.ndarray:
        return self._beam_cam_um(_pairs(tip_um, "tip_um") + self._centre_beam_tip_um)

    # --- the full chains ----------------------------------------------------------------------------------------

    def motor_deg_to_tip_um(self, motor_deg: ArrayLike) -> np.ndarray:
        return self.cam_um_to_tip_um(self.motor_deg_to_cam_um(motor_deg))

    def volts_to_tip_um(self, volts: ArrayLike) -> np.ndarray:
        return self.motor_deg_to_tip_um(self.volts_to_motor_deg(volts))

    def tip_um_to_motor_deg(self, tip_um: ArrayLike) -> np.ndarray:
        """Lever angles for tip targets; UnreachableError (naming the first point and edge) outside the square
        |x|, |y| <= reachable_half_width_um."""
        tip = _pairs(tip_um, "tip_um")
        if np.abs(tip).max(initial=0.0) > self._reach_um:
            self._raise_beyond_reach(tip)
        return np.degrees(self._motor_rad_for_cam(self.tip_um_to_cam_um(tip)))

    def _raise_beyond_reach(self, tip: np.ndarray) -> NoReturn:
        reach = self._reach_um
        beyond = np.stack([tip[..., 0] > reach, tip[..., 1] < -reach, tip[..., 0] < -reach, tip[..., 1] > reach], -1)
        index = _first(beyond)
        point, edge = index[:-1], index[-1]
        limit = (
            f"beyond the right edge, where lever 1 lifts off the cam: x <= {reach:g} um",
            f"beyond the upper edge, where lever 2 lifts off the cam: y >= {-reach:g} um",
            f"beyond the left edge, at the mechanical stop: x >= {-reach:g} um",
            f"beyond the lower edge, at the mechanical stop: y <= {reach:g} um",
        )[edge]
        raise UnreachableError(
            f"tip {_point_label(point)} (x={tip[point][0]:.1f} um, y={tip[point][1]:.1f} um) is unreachable: {limit}"
        )

    def tip_um_to_volts(self, tip_um: ArrayLike) -> np.ndarray:
        """Analog setpoints for tip targets; UnreachableError outside the reachable workspace or beyond v_limit_v."""
        tip = _pairs(tip_um, "tip_um")
        volts = self.motor_deg_to_volts(self.tip_um_to_motor_deg(tip))
        if np.abs(volts).max(initial=0.0) > self._v_limit_v:
            index = _first(np.abs(volts) > self._v_limit_v)
            point = index[:-1]
            raise UnreachableError(
                f"tip {_point_label(point)} (x={tip[point][0]:.1f} um, y={tip[point][1]:.1f} um) "
                f"needs v{index[-1] + 1} = {volts[index]:.3f} V, beyond the output limit "
                f"+-{self._v_limit_v:g} V"
            )
        return volts

    def reachable(self, tip_um: ArrayLike) -> np.ndarray:
        """(...) bool: which tip targets tip_um_to_volts accepts, without raising."""
        tip = _pairs(tip_um, "tip_um")
        inside = np.all(np.abs(tip) <= self._reach_um, axis=-1)
        cam = self.tip_um_to_cam_um(np.where(inside[..., None], tip, 0.0))
        volts = np.degrees(self._motor_rad_for_cam(cam)) / self._deg_per_v
        return inside & np.all(np.abs(volts) <= self._v_limit_v, axis=-1)

    # --- derivatives --------------------------------------------------------------------------------------------

    def jacobian_um_per_v(self, volts: ArrayLike) -> np.ndarray:
        """d tip / d volts, shape (..., 2, 2) with [..., i, j] = d tip_i / d v_j (analytic).

        The cam point solves P = S(h(theta, P)) with S the edge blends; differentiating,
        (1 - S' dh/dP) dP = S' dh/dtheta dtheta. Each h_i depends on its own angle and on the cam's other
        coordinate only, so the system is 2 x 2 with a closed-form inverse. The beam adds the constant delta / r_p.
        """
        theta = np.radians(self.volts_to_motor_deg(volts))
        cam, normal, along = self._solve_cam(theta)
        h, offset, root = self._contact_geometry(normal, along, cam)
        slope = self._edges.slope(h)
        dh_dother = self._crown_side * offset / root
        dh_dtheta = self._lever_um * (np.cos(theta) + self._lever_side * dh_dother * np.sin(theta))
        gain_own = slope * dh_dtheta
        gain_other = slope * dh_dother
        det = 1.0 - gain_other[..., 0] * gain_other[..., 1]
        cam_per_rad = np.empty(theta.shape + (2,))
        cam_per_rad[..., 0, 0] = gain_own[..., 0] / det
        cam_per_rad[..., 0, 1] = gain_other[..., 0] * gain_own[..., 1] / det
        cam_per_rad[..., 1, 0] = gain_other[..., 1] * gain_own[..., 0] / det
        cam_per_rad[..., 1, 1] = gain_own[..., 1] / det
        return cam_per_rad * (self._tip_per_cam * math.radians(self._deg_per_v))

    @property
    def tip_um_per_v_at_centre(self) -> tuple[float, float]:
        jacobian = self.jacobian_um_per_v(np.zeros(2))
        return float(jacobian[0, 0]), float(jacobian[1, 1])

    # --- axial deviation ----------------------------------------------------------------------------------------

    def tip_axial_shortening_um(self, tip_um: ArrayLike) -> np.ndarray:
        """How far the bent tube's tip has moved back along its axis from the unloaded tip (um, >= 0)."""
        cam = self.tip_um_to_cam_um(tip_um)
        r_p_mm = np.hypot(cam[..., 0], cam[..., 1]) * 1e-3
        a, s_l = self._a_mm, self._s_mm
        return 9.0 / 8.0 * r_p_mm**2 * (s_l - 7.0 * a / 15.0) / a**2 * 1e3

    def _fit_tip_plane(self) -> np.ndarray:
        """Least-squares plane z = alpha x + beta y + gamma through the tip over the linear workspace, z being the
        tip's axial position (towards the tissue) relative to the unloaded tip. The fit is over the continuous
        square: Gauss-Legendre nodes and weights make the normal equations exact for the quadratic shortening."""
        nodes, weights = np.polynomial.legendre.leggauss(_PLANE_FIT_NODES)
        gx, gy = np.meshgrid(nodes * self._half_widths_um[0], nodes * self._half_widths_um[1])
        tip = np.stack([gx.ravel(), gy.ravel()], axis=-1)
        root_weight = np.sqrt(np.outer(weights, weights).ravel())
        z = -self.tip_axial_shortening_um(tip)
        design = np.column_stack([tip, np.ones(len(tip))])
        return np.linalg.lstsq(design * root_weight[:, None], z * root_weight, rcond=None)[0]

    def tip_axial_deviation_um(self, tip_um: ArrayLike) -> np.ndarray:
        """Signed distance of the tip from the least-squares plane of the linear workspace (um): positive where the
        tip lies behind the plane (away from the tissue), negative in front of it."""
        tip = _pairs(tip_um, "tip_um")
        alpha, beta, gamma = self._plane
        z = -self.tip_axial_shortening_um(tip)
        return (alpha * tip[..., 0] + beta * tip[..., 1] + gamma - z) / math.sqrt(1.0 + alpha**2 + beta**2)
