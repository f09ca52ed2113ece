"""`tap evaluate`: run the paper's protocol or a perturbation grid and print the tables."""

from __future__ import annotations

import argparse

from tap_core.evaluation.protocol import (
    KEEP_VIDEOS,
    PAPER_SCENARIOS,
    REAL_WORLD_TASKS,
    EvalConfig,
    parse_models,
)
from tap_core.evaluation.runner import evaluate
from tap_core.evaluation.tables import format_tables


def _cmd(args: argparse.Namespace) -> int:
    overrides = {}
    scenarios = list(args.scenarios)
    if args.sweep:
        from tap_core.evaluation.grids import parse_sweep

        overrides = parse_sweep(args.sweep)
        scenarios = list(overrides)
    cfg = EvalConfig(models=parse_models(args.checkpoint), tasks=args.tasks, scenarios=scenarios,
                     trials=args.trials, workers=args.workers, seed=args.seed,
                     store_url=args.store, video_dir=args.video_dir,
                     keep_videos=args.keep_videos, overrides=overrides)
    if args.ray:
        from tap_core.evaluation.runner import evaluate_with_ray

        df = evaluate_with_ray(cfg, args.ray)
    else:
        df = evaluate(cfg)
    print(format_tables(df))
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="roll out checkpoints under scenarios; store results")
    p.add_argument("--checkpoint", nargs="+", required=True,
                   help="checkpoints (NAME=PATH or PATH) and/or 'expert'")
    p.add_argument("--tasks", nargs="+", default=list(REAL_WORLD_TASKS))
    p.add_argument("--scenarios", nargs="+", default=["standard"],
                   help=f"scenario presets, e.g. {' '.join(PAPER_SCENARIOS)}")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=1000, help="trial i uses seed + i")
    p.add_argument("--store", help="SQLAlchemy URL of the results store (default: workspace)")
    p.add_argument("--video-dir", help="folder for videos and traces")
    p.add_argument("--keep-videos", choices=KEEP_VIDEOS, default="failures")
    p.add_argument("--sweep", help="grid over one dimension, e.g. camera.azimuth=-30:30:10")
    p.add_argument("--ray", metavar="ADDRESS", help="run trials as Ray tasks on this cluster")
    p.set_defaults(func=_cmd)
