"""`endoscan replay FRAMES`: mosaic a recorded sequence offline with the live pipeline."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from drivers.recorded_frames import RecordingError
from endoscan.cli import CommandError
from endoscan.configuration import load_config
from endoscan.offline_replay import replay
from engine.bundle_calibration import BundleCalibrationError
from engine.imaging import ImagingError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("replay", help="mosaic a recorded sequence (TIFF stack, image folder or video)")
    parser.add_argument("frames", type=Path, help="multi-page TIFF, folder of images, or video file")
    parser.add_argument("--background", type=Path, help="darkfield background image")
    parser.add_argument("--probe", help="probe profile key (FoV, frame rate); default: the configured probe")
    parser.add_argument("--um-per-px", type=float, help="camera scale; default: meta.json beside FRAMES, else the FoV")
    parser.add_argument("--config", help="instrument configuration (TOML); default: the shipped one")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument(
        "--no-refine",
        dest="refine",
        action="store_false",
        help="write the live positions and mosaic, without the global pose-graph refinement",
    )
    parser.set_defaults(handler=_replay)


def _replay(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    probe_key = args.probe or config.probe
    if probe_key not in config.probes:
        raise CommandError(f"--probe: unknown probe {probe_key!r}; configured: {', '.join(sorted(config.probes))}")
    if args.um_per_px is not None and not args.um_per_px > 0:
        raise CommandError(f"--um-per-px must be positive, got {args.um_per_px}")
    try:
        summary = replay(
            args.frames,
            args.out,
            config.probes[probe_key],
            background_path=args.background,
            um_per_camera_px=args.um_per_px,
            refine=args.refine,
        )
    except (RecordingError, BundleCalibrationError, ImagingError) as error:
        raise CommandError(str(error)) from None
    print(json.dumps(summary.to_dict()))
    return 0
