"""`endoscan scan` and `endoscan ablate`: whole procedures on the simulated instrument, headless.

Both run on a virtual clock (deterministic, faster than real time) unless --realtime is given.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from drivers.sim.tissue import PhantomError
from endoscan.cli import CommandError
from endoscan.commands.plan_options import add_plan_arguments, plan_from_args
from endoscan.commands.sim_options import add_sim_arguments, config_from_args
from endoscan.procedures import ablate, open_session, run_scan
from endoscan.scan_outputs import write_events, write_scan_outputs, write_summary
from endoscan.session import SessionError
from engine.probe_calibration import ProbeCalibrationError


def register(subparsers: argparse._SubParsersAction) -> None:
    scan = subparsers.add_parser("scan", help="run a whole scan on the simulated instrument")
    add_plan_arguments(scan, pattern_positional=False)
    _add_common(scan)
    servo = scan.add_mutually_exclusive_group()
    servo.add_argument("--servo", dest="servo", action="store_true", default=True, help="visual servoing (default)")
    servo.add_argument("--no-servo", dest="servo", action="store_false", help="open loop")
    scan.set_defaults(handler=_scan)

    ablation = subparsers.add_parser("ablate", help="scan, aim the laser at a mosaic point, fire, and re-scan")
    ablation.add_argument("--target-um", required=True, help="X,Y on the first scan's mosaic (um)")
    ablation.add_argument("--diameter-um", type=float, default=1100.0, help="spiral diameter of both scans")
    ablation.add_argument("--speed-um-s", type=float, default=1000.0)
    _add_common(ablation)
    ablation.set_defaults(handler=_ablate)


def _add_common(parser: argparse.ArgumentParser) -> None:
    add_sim_arguments(parser)
    parser.add_argument("--realtime", action="store_true", help="run live on the real clock")
    parser.add_argument(
        "--calibration-dir",
        type=Path,
        help="load the probe's phi calibration from here if present (skipping the phi scans); save new ones here",
    )
    parser.add_argument("--out", required=True, type=Path, help="output directory")


def _scan(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    plan = plan_from_args(args, servo=args.servo)
    try:
        session = open_session(config, realtime=args.realtime, calibration_dir=args.calibration_dir)
        try:
            record, truth = run_scan(session, plan)
            summary = write_scan_outputs(session, record, truth, args.out)
            write_events(session, args.out)
        finally:
            session.close()
    except (SessionError, PhantomError, ProbeCalibrationError) as error:
        raise CommandError(str(error)) from None
    write_summary(args.out, summary)
    print(
        json.dumps(
            {
                "scan_id": summary["scan_id"],
                "status": summary["status"],
                "frames": summary["frames"],
                "out": str(args.out),
            }
        )
    )
    return 0


def _parse_target(text: str) -> tuple[float, float]:
    try:
        x_text, y_text = text.split(",")
        return float(x_text), float(y_text)
    except ValueError:
        raise CommandError(f"--target-um must be X,Y in um, got {text!r}") from None


def _ablate(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    target = _parse_target(args.target_um)
    try:
        summary = ablate(
            config,
            target,
            args.diameter_um,
            args.speed_um_s,
            args.out,
            realtime=args.realtime,
            calibration_dir=args.calibration_dir,
        )
    except (SessionError, PhantomError, ProbeCalibrationError) as error:
        raise CommandError(str(error)) from None
    print(json.dumps({"out": str(args.out), "laser": summary["laser"]}))
    return 0
