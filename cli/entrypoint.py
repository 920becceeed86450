"""The ``anatomap`` command line.

Each subcommand lives in its own module under :mod:`anatomap.cli.commands` and exposes
``register(subparsers)``, which adds a parser whose ``func`` default runs the command
and returns the exit status.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from anatomap.planner.errors import AnatomapError

__all__ = ["main"]

COMMAND_MODULES = [
    "anatomap.cli.commands.evaluate",
    "anatomap.cli.commands.compare",
    "anatomap.cli.commands.summarize",
    "anatomap.cli.commands.tune",
    "anatomap.cli.commands.serve",
    "anatomap.cli.commands.ingest",
    "anatomap.cli.commands.scenarios",
    "anatomap.cli.commands.phantoms",
    "anatomap.cli.commands.demo",
    "anatomap.cli.commands.robot_sim",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="anatomap",
        description="Plan and evaluate ultrasound sensing paths that map subsurface tumors.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except AnatomapError as exc:
        print(f"anatomap {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"anatomap {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
