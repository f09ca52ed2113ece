"""Measure the scripted experts' success: `python -m tap_core.cli.expert_eval --episodes 50`.

Episode i of a task uses seed i (the standard scenario unless --scenario is given), the same
seeds `tap collect expert` and the tests use.
"""

from __future__ import annotations

import argparse
import os

from tap_core.sim import TASKS
from tap_core.sim.expert_eval import evaluate_expert


def main(argv: list[str] | None = None) -> int:
    """CLI entry: print one line per task."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--tasks", nargs="*", default=sorted(TASKS))
    p.add_argument("--scenario", default=None)
    p.add_argument("--noise", type=float, default=0.0)
    args = p.parse_args(argv)
    print(f"{'task':26s} {'success':>8s} {'partial':>8s} {'steps':>6s} {'sec':>6s}")
    for task in args.tasks:
        r = evaluate_expert(task, args.episodes, args.scenario, args.noise)
        print(f"{r.task:26s} {r.success:8.2f} {r.partial:8.2f} {r.mean_steps_to_success:6.1f} "
              f"{r.seconds:6.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
