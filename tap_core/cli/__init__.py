"""The `tap` command. Each subcommand lives in its own module that exposes
`add_cli(subparsers)`, which adds its parser and sets `func` to the handler."""

from __future__ import annotations

import argparse
import importlib
import sys

from tap_core.errors import TapError

# subcommand name -> module that defines it (imported lazily, in this order)
COMMANDS = {
    "train": "tap_core.cli.train",
    "evaluate": "tap_core.cli.evaluate",
    "experiment": "tap_core.cli.experiment",
    "report": "tap_core.cli.report",
    "bench": "tap_core.cli.bench",
    "collect": "tap_core.cli.collect",
    "figures": "tap_core.cli.figures",
    "labels": "tap_core.cli.labels",
    "sweep": "tap_core.cli.sweep",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tap", description="TAP Workbench command line")
    sub = parser.add_subparsers(dest="command", required=True)
    for module in COMMANDS.values():
        importlib.import_module(module).add_cli(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        result = args.func(args)
    except TapError as err:
        print(f"tap {args.command}: error: {err}", file=sys.stderr)
        return 2
    return int(result or 0)
