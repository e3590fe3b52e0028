"""Command-line options that configure the simulated instrument (shared by `sim record` and `scan`)."""

from __future__ import annotations

import argparse

from endoscan.configuration import EndoscanConfig, load_config, parse_config


def add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="instrument configuration (TOML); default: the shipped one")
    parser.add_argument("--phantom", help="tissue: grid, fibres, cells or an image file (needs --um-per-px)")
    parser.add_argument("--um-per-px", type=float, help="scale of an image phantom")
    parser.add_argument("--disturbance-um-s", type=float, help="speed of the random stage motion")
    parser.add_argument("--disturbance-range-um", type=float, help="range (+-) of the random stage motion")
    parser.add_argument("--no-deformation", action="store_true", help="no tissue drag by the probe")
    parser.add_argument("--probe", help="probe profile key in the configuration")
    parser.add_argument("--seed", type=int, help="random seed of the simulated world")


def config_from_args(args: argparse.Namespace) -> EndoscanConfig:
    """The configuration with the command line's simulation overrides applied and validated like a file."""
    base = load_config(args.config)
    data = base.model_dump(mode="json")
    tissue = data["simulation"]["tissue"]
    if args.phantom is not None:
        tissue["phantom"] = args.phantom
    if args.um_per_px is not None:
        tissue["image_um_per_px"] = args.um_per_px
    if args.disturbance_um_s is not None:
        tissue["disturbance_speed_um_s"] = args.disturbance_um_s
    if args.disturbance_range_um is not None:
        tissue["disturbance_range_um"] = args.disturbance_range_um
    if args.no_deformation:
        tissue["deformation"] = False
    if args.seed is not None:
        data["simulation"]["seed"] = args.seed
    if args.probe is not None:
        data["probe"] = args.probe
    return parse_config(data, source="command line")
