"""Benchmarks of `tap experiment`: the measured rates its plan uses, the default experiment's
estimated minutes per phase from them, and the phase timings of a smoke-scale run."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from tap_core.bench import BenchOptions
from tap_core.experiment import Experiment, measure_rates, plan, run_experiment


def bench(args: BenchOptions) -> dict[str, float]:
    """experiment.rate.*: play robot-seconds per wall-second, seconds per expert episode and
    per training step (one process); experiment.default_min.<phase> and .total: the default
    scale's plan from those rates (target: total <= 90); experiment.smoke_s.<phase>: seconds
    of each phase of a smoke-scale experiment run here from nothing (skipped with --quick)."""
    with tempfile.TemporaryDirectory(prefix="tap-bench-exp-") as tmp:
        default = Experiment(scale="default", out=str(Path(tmp) / "default"),
                             workers=args.workers)
        rates = measure_rates(default)
        out = {f"experiment.rate.{k}": round(v, 4) for k, v in rates.items()}
        rows = plan(default, rates)
        out |= {f"experiment.default_min.{r.phase}": round(r.minutes, 1) for r in rows}
        out["experiment.default_min.total"] = round(sum(r.minutes for r in rows), 1)
        if not args.quick:
            smoke = Experiment(scale="smoke", out=str(Path(tmp) / "smoke"), workers=args.workers)
            run_experiment(smoke)
            phases = json.loads((smoke.root / "phases.json").read_text())
            out |= {f"experiment.smoke_s.{k}": v["seconds"] for k, v in phases.items()}
    return out
