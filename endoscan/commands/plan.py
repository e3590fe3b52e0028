"""`endoscan plan spiral|raster|linear ...`: dry-run a scan plan and print what it would do.

Nothing moves: the plan is validated (fields, workspace), expanded into its trajectory and summarised (points, length,
duration, covered area, overlaps), as a short table or, with --json, as one JSON object for scripts.
"""

from __future__ import annotations

import argparse
import json

from endoscan.cli import CommandError
from endoscan.commands.plan_options import add_plan_arguments, checked_trajectory, plan_from_args
from endoscan.configuration import EndoscanConfig, load_config, parse_config
from engine.trajectory import PlanFigures, plan_figures


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "plan", help="validate a scan plan and print its figures (nothing moves)", description=__doc__.splitlines()[0]
    )
    add_plan_arguments(parser, pattern_positional=True)
    parser.add_argument("--probe", help="probe profile key in the configuration (default: the configured one)")
    parser.add_argument("--config", help="instrument configuration (TOML); default: the shipped one")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.set_defaults(handler=_plan)


def _config(args: argparse.Namespace) -> EndoscanConfig:
    config = load_config(args.config)
    if args.probe is None:
        return config
    if args.probe not in config.probes:
        raise CommandError(f"--probe: unknown probe {args.probe!r}; configured: {', '.join(sorted(config.probes))}")
    data = config.model_dump(mode="json")
    data["probe"] = args.probe
    return parse_config(data, source="command line")


def _table(figures: PlanFigures, probe_label: str) -> str:
    turn = figures.turn_to_turn_overlap
    rows = [
        ("pattern", figures.pattern),
        ("probe", f"{probe_label} (FoV {figures.fov_um:g} um)"),
        ("points", f"{figures.points}"),
        ("length", f"{figures.length_um / 1e3:.2f} mm"),
        ("duration", f"{figures.duration_s:.2f} s at {figures.speed_um_s:g} um/s"),
        ("area covered", f"{figures.area_mm2:.2f} mm^2"),
        ("pitch", "-" if figures.pitch_um is None else f"{figures.pitch_um:g} um"),
        ("overlap frame-to-frame", f"{figures.frame_to_frame_overlap:.1%}"),
        ("overlap turn-to-turn", "-" if turn is None else f"{turn:.1%}"),
    ]
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)


def _plan(args: argparse.Namespace) -> int:
    config = _config(args)
    trajectory = checked_trajectory(plan_from_args(args), config)
    figures = plan_figures(trajectory, config.active_probe)
    if args.json:
        print(json.dumps(figures.to_dict()))
    else:
        print(_table(figures, config.active_probe.label))
    return 0
