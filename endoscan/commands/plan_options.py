"""Command-line options that describe a scan plan (shared by `plan`, `sim record` and `scan`)."""

from __future__ import annotations

import argparse

from endoscan.cli import CommandError
from engine.config import InstrumentConfig
from engine.trajectory import Pattern, PlanError, ScanPlan, Trajectory, build_trajectory, check_workspace, parse_plan

_PLAN_FIELDS = (
    "diameter_um",
    "width_um",
    "height_um",
    "length_um",
    "angle_deg",
    "centre_x_um",
    "centre_y_um",
    "speed_um_s",
    "pitch_um",
)


def add_plan_arguments(parser: argparse.ArgumentParser, *, pattern_positional: bool) -> None:
    patterns = [p.value for p in Pattern]
    if pattern_positional:
        parser.add_argument("pattern", choices=patterns, help="scan pattern")
    else:
        parser.add_argument("--pattern", choices=patterns, default=Pattern.SPIRAL.value, help="scan pattern")
    parser.add_argument("--diameter-um", type=float, help="spiral diameter")
    parser.add_argument("--width-um", type=float, help="raster width (along the lines)")
    parser.add_argument("--height-um", type=float, help="raster height (across the lines)")
    parser.add_argument("--length-um", type=float, help="linear scan length")
    parser.add_argument("--angle-deg", type=float, help="linear scan direction (0 = +x)")
    parser.add_argument("--centre-x-um", type=float, help="plan centre, drive frame")
    parser.add_argument("--centre-y-um", type=float, help="plan centre, drive frame")
    parser.add_argument("--speed-um-s", type=float, default=1000.0, help="speed along the path")
    parser.add_argument("--pitch-um", type=float, help="spacing of spiral turns / raster lines (default from the FoV)")


def plan_from_args(args: argparse.Namespace, servo: bool = True) -> ScanPlan:
    values = {name: getattr(args, name) for name in _PLAN_FIELDS if getattr(args, name, None) is not None}
    try:
        return parse_plan({"pattern": args.pattern, "servo": servo, **values})
    except PlanError as error:
        raise CommandError(f"invalid plan: {error}") from None


def checked_trajectory(plan: ScanPlan, config: InstrumentConfig) -> Trajectory:
    """Build the plan's trajectory and refuse it, naming the first offending point, if it leaves the workspace."""
    try:
        trajectory = build_trajectory(plan, config)
        check_workspace(trajectory, config.workspace)
    except ValueError as error:
        raise CommandError(f"invalid plan: {error}") from None
    return trajectory
