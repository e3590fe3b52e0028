"""The kinematics the 1 kHz control loop needs, as lookup tables: one set-point in, two voltages out, in microseconds.

engine.kinematics solves the mechanism exactly (a fixed point through the cam's crown, closed-form lever angles, the
beam formulas) with numpy over arrays: right for planning whole trajectories, but for the single point of each
control tick numpy's per-call overhead makes it 30-70 us a conversion, most of the loop's own time. The maps are smooth
over the linear workspace (the departure from linear is a few um over 3.7 mm; the edge blends bend over 100 um), so
bilinear interpolation on a fine grid reproduces them to far below the hall sensors' resolution, read with plain
Python floats and lists in a few microseconds.

InverseTable maps a tip set-point (um) to the two analog voltages; ForwardTable maps the controllers' measured
output angles (deg) back to the tip (um). Both are built from engine.kinematics at start-up, so they can never
disagree with it by more than the interpolation error, which tests/test_kinematics_tables.py bounds. A point outside a
table's grid goes to the exact kinematics, which also names what is unreachable.
"""

from __future__ import annotations

import math

import numpy as np

from engine.config import InstrumentConfig
from engine.kinematics import Kinematics

INVERSE_STEP_UM = 25.0
"""Grid spacing of the inverse table: interpolation error below 0.001 um of tip over the linear square."""
FORWARD_STEP_DEG = 0.25
"""Grid spacing of the forward table (~70 um of tip travel): interpolation error below 0.05 um."""
TABLE_MARGIN_UM = 50.0
"""The inverse table reaches this far beyond the linear square (set-points are clamped to the square)."""


class _Grid:
    """Values of a smooth map R^2 -> R^2 on a regular grid, interpolated bilinearly from Python lists."""

    def __init__(self, lo: float, step: float, count: int, values: np.ndarray) -> None:
        self._lo = lo
        self._step = step
        self._last_cell = count - 2
        self._hi = lo + step * (count - 1)
        # Rows of (a, b) tuples: indexing lists of floats is several times faster than indexing a numpy array.
        self._rows = [[(float(a), float(b)) for a, b in row] for row in values]

    def contains(self, u: float, v: float) -> bool:
        return self._lo <= u <= self._hi and self._lo <= v <= self._hi

    def at(self, u: float, v: float) -> tuple[float, float]:
        """The interpolated value at (u, v); the caller has checked contains(u, v)."""
        fu = (u - self._lo) / self._step
        fv = (v - self._lo) / self._step
        i = min(int(fu), self._last_cell)
        j = min(int(fv), self._last_cell)
        tu, tv = fu - i, fv - j
        row0, row1 = self._rows[j], self._rows[j + 1]
        a00, b00 = row0[i]
        a10, b10 = row0[i + 1]
        a01, b01 = row1[i]
        a11, b11 = row1[i + 1]
        w00, w10, w01, w11 = (1 - tu) * (1 - tv), tu * (1 - tv), (1 - tu) * tv, tu * tv
        return (a00 * w00 + a10 * w10 + a01 * w01 + a11 * w11, b00 * w00 + b10 * w10 + b01 * w01 + b11 * w11)


def _grid_axis(half_width: float, step: float) -> tuple[float, int]:
    count = int(math.ceil(2.0 * half_width / step)) + 1
    return -step * (count - 1) / 2.0, count


class InverseTable:
    """Tip set-point (um) -> analog voltages (V) over the linear workspace, exact outside it."""

    def __init__(self, kinematics: Kinematics, half_width_um: float, step_um: float = INVERSE_STEP_UM) -> None:
        self._kinematics = kinematics
        lo, count = _grid_axis(half_width_um, step_um)
        axis = lo + step_um * np.arange(count)
        xx, yy = np.meshgrid(axis, axis)  # rows along y, columns along x
        volts = kinematics.tip_um_to_volts(np.stack([xx, yy], axis=-1))
        self._grid = _Grid(lo, step_um, count, volts)

    def volts(self, x_um: float, y_um: float) -> tuple[float, float]:
        if self._grid.contains(x_um, y_um):
            return self._grid.at(x_um, y_um)
        v1, v2 = self._kinematics.tip_um_to_volts(np.array([x_um, y_um]))
        return float(v1), float(v2)


class ForwardTable:
    """Measured output angles (deg) -> tip (um) over the angles the voltage limit allows, exact outside them."""

    def __init__(self, kinematics: Kinematics, half_range_deg: float, step_deg: float = FORWARD_STEP_DEG) -> None:
        self._kinematics = kinematics
        lo, count = _grid_axis(half_range_deg, step_deg)
        axis = lo + step_deg * np.arange(count)
        aa, bb = np.meshgrid(axis, axis)
        tips = kinematics.motor_deg_to_tip_um(np.stack([aa, bb], axis=-1))
        self._grid = _Grid(lo, step_deg, count, tips)

    def tip_um(self, angle1_deg: float, angle2_deg: float) -> tuple[float, float]:
        if self._grid.contains(angle1_deg, angle2_deg):
            return self._grid.at(angle1_deg, angle2_deg)
        x, y = self._kinematics.motor_deg_to_tip_um(np.array([angle1_deg, angle2_deg]))
        return float(x), float(y)


_TABLES: dict[str, tuple[InverseTable, ForwardTable]] = {}


def kinematics_tables(config: InstrumentConfig) -> tuple[InverseTable, ForwardTable]:
    """The control loop's tables for this instrument, built once per geometry (tube, actuator, workspace: all the
    kinematics reads), so that the many engines of a test run or a restarted session cost no rebuild."""
    key = "|".join(section.model_dump_json() for section in (config.tube, config.actuator, config.workspace))
    tables = _TABLES.get(key)
    if tables is None:
        kinematics = Kinematics(config)
        workspace = config.workspace
        half_width_um = max(workspace.half_width_x_um, workspace.half_width_y_um) + TABLE_MARGIN_UM
        half_range_deg = config.actuator.v_limit_v * config.actuator.deg_per_v + FORWARD_STEP_DEG
        tables = _TABLES[key] = (InverseTable(kinematics, half_width_um), ForwardTable(kinematics, half_range_deg))
    return tables
