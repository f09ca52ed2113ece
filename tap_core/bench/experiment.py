"""Benchmarks of `tap experiment`: the measured rates its plan uses, the default experiment's
estimated minutes per phase from them, and the phase timings of a smoke-scale run."""

from __future__ import annotations

import json
import statistics
import tempfile
from pathlib import Path

from tap_core.bench import HERE, BenchOptions, base_tree, in_tree
from tap_core.bench.train import step_shares
from tap_core.experiment import Experiment, measure_rates, plan, run_experiment
from tap_core.experiment.planning import PhaseCost

PLAN_CHILD = """import json, sys, tempfile
from pathlib import Path
from tap_core.experiment import Experiment, measure_rates, plan
with tempfile.TemporaryDirectory() as tmp:
    default = Experiment(scale="default", out=str(Path(tmp) / "default"), workers=int(sys.argv[1]))
    rows = plan(default, measure_rates(default))
print(json.dumps({"total": sum(r.minutes for r in rows), **{r.phase: r.minutes for r in rows}}))
"""


def bench(args: BenchOptions) -> dict[str, float]:
    """experiment.rate.*: play robot-seconds per wall-second, seconds per expert episode and
    per training step (one process); experiment.default_min.<phase> and .total: the default
    scale's plan from those rates (issue 46's target: total <= 45); experiment.floor_min.*: that
    plan with each training phase cut to its step's share in the convolutions, matmuls and
    attention (`kernels`), and with the GELUs too (`kernels_gelu`): what fusing every
    memory-bound pass could at best give (`floor_minutes`); experiment.smoke_s.<phase>: seconds
    of each phase of a smoke-scale experiment run here from nothing (skipped with --quick).
    With --base, the base tree's plan and this tree's, each priced by its own code in a fresh
    process, interleaved over two rounds (experiment.base_min.* / experiment.tree_min.*)."""
    base = base_tree(args)
    out = _priced(args)
    if base is not None:
        out |= _beside_base(base, args.workers)
    return out


def _beside_base(base: Path, workers: int, rounds: int = 2) -> dict[str, float]:
    """Medians of each tree's plan, in minutes per phase, timed base, this, base, this."""
    runs: dict[str, list[dict]] = {"base": [], "tree": []}
    for _ in range(rounds):
        for name, tree in (("base", base), ("tree", HERE)):
            runs[name].append(in_tree(tree, PLAN_CHILD, [str(workers)]))
    out = {f"experiment.{name}_min.{phase}": round(statistics.median(r[phase] for r in rows), 1)
           for name, rows in runs.items() for phase in rows[0]}
    out["experiment.base_total_ratio"] = (out["experiment.tree_min.total"]
                                          / out["experiment.base_min.total"])
    return out


def _priced(args: BenchOptions) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="tap-bench-exp-") as tmp:
        default = Experiment(scale="default", out=str(Path(tmp) / "default"),
                             workers=args.workers)
        rates = measure_rates(default)
        out = {f"experiment.rate.{k}": round(v, 4) for k, v in rates.items()}
        rows = plan(default, rates)
        out |= {f"experiment.default_min.{r.phase}": round(r.minutes, 1) for r in rows}
        out["experiment.default_min.total"] = round(sum(r.minutes for r in rows), 1)
        out |= floor_minutes(rows, step_shares(2 if args.quick else 5))
        if not args.quick:
            smoke = Experiment(scale="smoke", out=str(Path(tmp) / "smoke"), workers=args.workers)
            run_experiment(smoke)
            phases = json.loads((smoke.root / "phases.json").read_text())
            out |= {f"experiment.smoke_s.{k}": v["seconds"] for k, v in phases.items()}
    return out


TRAINED_BY = {"stage1": "stage1", "policies": "stage2"}  # plan phase -> the step it trains


def floor_minutes(rows: list[PhaseCost], shares: dict[str, tuple[float, float]]) -> dict[str, float]:
    """The plan's total with each training phase's minutes times its step's kernel share
    (`step_shares`: without, then with the GELUs), the other phases as priced; and the shares
    themselves. The policies phase runs two steps side by side; its share is the lone step's."""
    out = {f"experiment.kernel_share.{stage}": round(k, 3) for stage, (k, _) in shares.items()}
    out |= {f"experiment.kernel_gelu_share.{stage}": round(g, 3)
            for stage, (_, g) in shares.items()}
    for i, name in enumerate(("kernels", "kernels_gelu")):
        out[f"experiment.floor_min.{name}"] = round(sum(
            r.minutes * (shares[TRAINED_BY[r.phase]][i] if r.phase in TRAINED_BY else 1.0)
            for r in rows), 1)
    return out
