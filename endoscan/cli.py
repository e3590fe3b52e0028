"""The `endoscan` command line.

Each subcommand lives in its own module under endoscan.commands and exposes register(subparsers). A command that
cannot do its job raises CommandError (or ConfigError); main() prints that as one line and exits 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from engine.config import ConfigError

COMMAND_MODULES = (
    "endoscan.commands.plan",
    "endoscan.commands.sim",
    "endoscan.commands.bundle",
    "endoscan.commands.replay",
    "endoscan.commands.scan",
    "endoscan.commands.doctor",
    "endoscan.commands.serve",
    "endoscan.commands.cert",
    "endoscan.commands.audit",
)


class CommandError(Exception):
    """A user-facing failure of a command, reported as one line."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="endoscan",
        description="Console software for a robotic endomicroscopy scanner (simulated instrument by default).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return int(args.handler(args) or 0)
    except (CommandError, ConfigError) as error:
        print(f"endoscan {args.command}: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    # Under `python -m endoscan.cli` this file is __main__, a second copy of the module: run the importable one, so
    # that the CommandError the commands import from endoscan.cli is the class main() catches.
    from endoscan.cli import main as package_main

    sys.exit(package_main())
