"""Evaluate the bundled fixture checkpoints again with the default experiment's protocol and
replace `fixtures/results.db` and `fixtures/eval/` with the result (traces carry their actions
since trace version 2, which replays drive). Checkpoints, datasets and experiment.json stay.

    MUJOCO_GL=egl python scripts/refresh_fixture_results.py --out runs/refix --workers 2
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from tap_core.experiment import Experiment, evaluate_models, export_results
from tap_core.workspace import FIXTURES


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/refix", help="run folder for the new store")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--dest", default=str(FIXTURES), help="fixtures folder to update")
    args = parser.parse_args()
    exp = Experiment(scale="default", out=args.out, workers=args.workers, seed=0)
    paths = {}
    for name in ("stage2", "bc"):
        run = exp.root / "runs" / name
        run.mkdir(parents=True, exist_ok=True)
        for suffix in (".safetensors", ".json"):
            shutil.copy2(FIXTURES / "checkpoints" / f"{name}{suffix}", run / f"final{suffix}")
        paths[name] = str(run / "final.safetensors")
    df = evaluate_models(exp, paths)
    print(f"evaluated {len(df)} episodes into {exp.root / 'results.db'}")
    export_results(exp.root, Path(args.dest))
    print(f"replaced {args.dest}/results.db and {args.dest}/eval")


if __name__ == "__main__":
    main()
