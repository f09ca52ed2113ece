"""`tap experiment`: the whole experiment from nothing, and the fixtures.

The options are Experiment's fields (tap_core/experiment/config.py) plus the fixture export.
`--train-seeds 0 1 2` trains and tests every arm once per training seed; `--plan` prices all
of them. The comparisons read one training run, so they are refused with several training
seeds before anything runs; the fixture export of such a run copies its seed tables alone.
`--ray ADDRESS --store postgresql+psycopg://...` runs every phase as Ray tasks on that cluster
(tap_core/experiment/cluster.py), its files in `--shared-dir PATH` or, without one, shipped
through Ray's object store; `--plan` then prices it there too. `--export-fixtures` of a run
with a PostgreSQL --store writes that server's test rows into the fixtures' results.db."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from tap_core import experiment  # each step looked up when called: tests replace them
from tap_core.cli._tyro import parse
from tap_core.errors import ConfigError
from tap_core.experiment import Experiment, cluster, planning


@dataclass
class ExperimentArgs:
    """Collect, train Stage 1 / Stage 2 / BC, evaluate (resumable)."""

    experiment: tyro.conf.OmitArgPrefixes[Experiment]
    export_fixtures: Path | None = None  # then copy the fixtures into this folder
    export_only: bool = False  # only export an existing run
    pool_with: str | None = None
    """with --export-fixtures and --train-seeds: pool this run's seed tables into the run of
    this name exported there before (same recipe, other training seeds), not a folder of its
    own"""
    plan: bool = False  # print each phase's work and estimated cost here, run nothing
    compare: Literal["data_efficiency", "azimuth", "stage1_scale"] | None = None
    """after the experiment (resumed if done): data_efficiency (TAP and BC with fewer demos,
    --demos), azimuth (the selected policies over camera.azimuth=-30:30:5, 4 test trials) or
    stage1_scale (TAP with Stage 1 on 40% and 70% of the task-agnostic episodes, SIMPLER four)"""
    demos: list[int] = field(default_factory=lambda: [25, 50, 100])
    """demos per real-world task for --compare data_efficiency"""


def run(argv: Sequence[str], prog: str) -> int:
    """Run the experiment, then export its fixtures if asked."""
    args = parse(ExperimentArgs, argv, prog)
    experiment.check_recipe(args.experiment)  # before a plan, a resume or an export
    if args.compare:
        args.experiment.single_seed(f"--compare {args.compare}")
    if args.pool_with is not None and not (args.export_fixtures and args.experiment.seeded):
        raise ConfigError("--pool-with pools the seed tables of an export: give "
                          "--export-fixtures and --train-seeds")
    if args.plan:
        rates = experiment.measure_rates(args.experiment)
        rows = experiment.plan(args.experiment, rates)
        if args.experiment.ray is None:
            print(experiment.format_plan(rows, rates))
            return 0
        res = cluster.resources(args.experiment.ray)
        print(experiment.format_plan(planning.on_cluster(args.experiment, rows, res), rates,
                                     cluster.describe(res)))
        return 0
    if not args.export_only:
        experiment.run_experiment(args.experiment)
    if args.compare == "data_efficiency":
        table = experiment.data_efficiency(args.experiment, tuple(args.demos))
        print(table.to_string(index=False))
    if args.compare == "stage1_scale":
        print(experiment.stage1_scale(args.experiment).round(1).to_string(index=False))
    if args.compare == "azimuth":
        print(experiment.azimuth_curve(args.experiment).round(1).to_string(index=False))
    if args.export_fixtures:
        experiment.export_fixtures(args.experiment, args.export_fixtures,
                                   pool_with=args.pool_with)
    return 0
