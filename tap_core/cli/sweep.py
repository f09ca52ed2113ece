"""`tap sweep`: the Stage 1 x Stage 2 budget sweep."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tap_core.errors import ConfigError
from tap_core.scaling.budget_sweep import SIMPLER_TASKS, SweepConfig, check_protocol, run_sweep
from tap_core.scaling.table import (
    describe,
    summarize,
)


def parse_steps(text: str) -> int:
    """A step count as typed: 500, 2000 or 2k."""
    try:
        value = float(text[:-1]) * 1000 if text.lower().endswith("k") else float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r} is not a step count (e.g. 500 or 2k)") from err
    if value < 0 or value != int(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole, non-negative step count")
    return int(value)


def parse_option(text: str) -> tuple[str, object]:
    """A `KEY=VALUE` training option; VALUE is read as JSON when it parses, else as text."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"{text!r} is not KEY=VALUE")
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value


def _cmd(args: argparse.Namespace) -> int:
    cfg = SweepConfig(
        stage1_steps=args.stage1_steps,
        stage2_steps=args.stage2_steps,
        data_play=args.data_play,
        data_expert=args.data_expert,
        out=args.out,
        trials=args.trials,
        tasks=args.tasks,
        scenario=args.scenario,
        workers=args.workers,
        seed=args.seed,
        batch_size=args.batch_size,
        csv=args.csv,
        keep_videos=args.keep_videos,
        train_options=dict(args.set or []),
    )
    for path in (*cfg.data_play, *cfg.data_expert):
        if not path.is_dir():
            raise ConfigError(f"data folder {path} does not exist")
    check_protocol(cfg)  # before hours of training, not after
    table = run_sweep(cfg)
    summary = summarize(table)
    print(f"wrote {cfg.csv} ({len(table)} cells)")
    for line in describe(summary):
        print("  " + line.replace("**", ""))
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register `tap sweep`."""
    p = sub.add_parser("sweep", help="Stage 1 x Stage 2 budget sweep, evaluated per cell")
    p.add_argument(
        "--stage1-steps",
        nargs="+",
        type=parse_steps,
        required=True,
        help="Stage 1 budgets (checkpoints of one run), e.g. 500 1000 2k",
    )
    p.add_argument(
        "--stage2-steps",
        nargs="+",
        type=parse_steps,
        required=True,
        help="Stage 2 budgets (checkpoints of each Stage 2 run)",
    )
    p.add_argument(
        "--data-play",
        nargs="+",
        type=Path,
        required=True,
        help="Stage 1 dataset folders (random play, other-task demos)",
    )
    p.add_argument(
        "--data-expert",
        nargs="+",
        type=Path,
        required=True,
        help="Stage 2 dataset folders (expert demos of the target tasks)",
    )
    p.add_argument("--out", type=Path, required=True, help="folder for runs and results")
    p.add_argument("--trials", type=int, default=24, help="episodes per task per cell")
    p.add_argument("--tasks", nargs="+", default=list(SIMPLER_TASKS), help="sim tasks")
    p.add_argument("--scenario", default="standard", help="evaluation scenario preset")
    p.add_argument("--workers", type=int, default=1, help="evaluation processes")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--batch-size", type=int, default=64, help="training batch size")
    p.add_argument(
        "--csv",
        type=Path,
        default=None,
        help="grid CSV path (default <workspace>/sweeps/<OUT name>.csv, where the "
        "Scaling page finds it)",
    )
    p.add_argument(
        "--keep-videos",
        choices=("none", "failures", "all"),
        default="none",
        help="evaluation videos to keep (default none: a sweep evaluates many cells)",
    )
    p.add_argument(
        "--set",
        action="append",
        type=parse_option,
        metavar="KEY=VALUE",
        help="another TrainConfig field for every run, e.g. --set lr=3e-4 --set augment=true",
    )
    p.set_defaults(func=_cmd)
