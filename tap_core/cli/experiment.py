"""`tap experiment`: the whole experiment from nothing, and the fixtures."""

from __future__ import annotations

import argparse
from pathlib import Path

from tap_core.experiment import SCALES, Experiment, export_fixtures, run


# ----------------------------------------------------------------------------- CLI
def _cmd(args: argparse.Namespace) -> int:
    exp = Experiment(scale=args.scale, out=args.out, workers=args.workers, seed=args.seed)
    if not args.export_only:
        run(exp)
    if args.export_fixtures:
        export_fixtures(exp, Path(args.export_fixtures))
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help="collect, train Stage 1 / Stage 2 / BC, evaluate")
    p.add_argument("--scale", choices=sorted(SCALES), default="smoke")
    p.add_argument("--out", default="runs/experiment", help="output folder (resumable)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--export-fixtures", metavar="DIR", help="then copy the fixtures into DIR")
    p.add_argument("--export-only", action="store_true", help="only export an existing run")
    p.set_defaults(func=_cmd)
