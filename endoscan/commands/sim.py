"""`endoscan sim record`: a recording of the simulated instrument scanning open loop, with its ground truth."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from drivers.sim.tissue import PhantomError
from endoscan.cli import CommandError
from endoscan.commands.plan_options import add_plan_arguments, checked_trajectory, plan_from_args
from endoscan.commands.sim_options import add_sim_arguments, config_from_args
from endoscan.sim_recording import record_open_loop


def register(subparsers: argparse._SubParsersAction) -> None:
    sim = subparsers.add_parser("sim", help="the simulated instrument")
    sim_commands = sim.add_subparsers(dest="sim_command", metavar="SUBCOMMAND", required=True)
    record = sim_commands.add_parser("record", help="drive the simulated instrument open loop and record raw frames")
    add_plan_arguments(record, pattern_positional=False)
    add_sim_arguments(record)
    record.add_argument("--out", required=True, type=Path, help="output directory")
    record.set_defaults(handler=_record)


def _record(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    plan = plan_from_args(args, servo=False)
    trajectory = checked_trajectory(plan, config)
    try:
        summary = record_open_loop(config, trajectory, args.out)
    except PhantomError as error:
        raise CommandError(str(error)) from None
    print(
        json.dumps({"frames": summary.frames, "duration_s": round(summary.duration_s, 3), "out": str(summary.out_dir)})
    )
    return 0
