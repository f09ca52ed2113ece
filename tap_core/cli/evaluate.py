"""`tap evaluate`: run the paper's protocol or a perturbation grid and print the tables.

The options are EvalConfig's fields (tap_core/evaluation/protocol.py) plus --sweep and --ray.
`--split val|test` draws the seeds from that split's range (`--seed` is then an offset in it)
and records the split with every stored row; a test run refuses a checkpoint selected on test."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import tyro

from tap_core.cli._tyro import parse
from tap_core.evaluation import runner
from tap_core.evaluation.grids import parse_sweep
from tap_core.evaluation.protocol import EvalConfig
from tap_core.evaluation.tables.success import format_tables


@dataclass
class EvaluateArgs:
    """Roll out checkpoints under scenarios; store results."""

    config: tyro.conf.OmitArgPrefixes[EvalConfig]
    sweep: str | None = None  # grid over one dimension, e.g. camera.azimuth=-30:30:10
    ray: str | None = None  # run trials as Ray tasks on the cluster at this ADDRESS

    def eval_config(self) -> EvalConfig:
        """The config to run: --sweep replaces the scenarios by the grid's points."""
        cfg = dataclasses.replace(self.config, tasks=list(self.config.tasks))
        if not self.sweep:
            return cfg
        overrides = parse_sweep(self.sweep)
        return dataclasses.replace(cfg, scenarios=list(overrides), overrides=overrides)


def run(argv: Sequence[str], prog: str) -> int:
    """Evaluate and print the tables."""
    args = parse(EvaluateArgs, argv, prog)
    cfg = args.eval_config()
    df = runner.evaluate_with_ray(cfg, args.ray) if args.ray else runner.evaluate(cfg)
    print(format_tables(df))
    return 0
