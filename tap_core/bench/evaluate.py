"""Benchmarks of evaluation throughput."""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from tap_core import checkpoint
from tap_core.bench import HERE, BenchOptions, base_tree, in_tree
from tap_core.errors import TapError
from tap_core.evaluation.protocol import EXPERT, REAL_WORLD_TASKS, EvalConfig
from tap_core.evaluation.runner import evaluate
from tap_core.model import Stage
from tap_core.workspace import workspace_dir

TRIAL_CHILD = """import json, statistics, sys, tempfile, time
import torch
from tap_core.evaluation.protocol import Job
from tap_core.evaluation.rollout import run_job
torch.set_num_threads(1)  # as an evaluation worker runs
ms = []
with tempfile.TemporaryDirectory() as out:
    for trial in range(int(sys.argv[2]) + 1):  # the first loads the policy and builds the scene
        job = Job(model="bench", checkpoint=sys.argv[1], task="put_carrot_on_plate",
                  scenario="standard", trial=trial, seed=trial, perturbation={}, uid=str(trial))
        t0 = time.perf_counter()
        row = run_job(job, out, "none")
        ms.append(1000 * (time.perf_counter() - t0) / row["steps"])
print(json.dumps({"step_ms": statistics.median(ms[1:])}))
"""


# ----------------------------------------------------------------------------- bench
def bench(args: BenchOptions) -> dict[str, float]:
    """eval.episodes_per_min with N workers (the bench checkpoint, else the scripted expert, on
    carrot + pumpkin) and the projected wall time of the real-world protocol (2 tasks x 5
    scenarios x 20 x 2 models). With --base: ms per step of an evaluation trial (`run_job`,
    one thread, the carrot task, no video) in each tree, in fresh processes, interleaved base,
    this over three rounds (eval.trial_step_ms / eval.base_trial_step_ms, and their ratio)."""
    ckpt = bench_checkpoint(workspace_dir())
    out = _throughput(args, ckpt)
    base = base_tree(args)
    if base is not None:
        out |= _beside_base(base, ckpt or EXPERT, 4 if args.quick else 8)
    return out


def _beside_base(base: Path, ckpt: str, trials: int, rounds: int = 3) -> dict[str, float]:
    times: dict[str, list[float]] = {"base": [], "tree": []}
    for _ in range(rounds):
        for name, tree in (("base", base), ("tree", HERE)):
            times[name].append(in_tree(tree, TRIAL_CHILD, [ckpt, str(trials)])["step_ms"])
    tree, old = statistics.median(times["tree"]), statistics.median(times["base"])
    return {"eval.trial_step_ms": tree, "eval.base_trial_step_ms": old,
            "eval.base_speedup": old / tree}


def _throughput(args: BenchOptions, ckpt: str | None) -> dict[str, float]:
    trials = 2 if args.quick else 4
    with tempfile.TemporaryDirectory() as tmp:
        cfg = EvalConfig(models={"bench": ckpt or EXPERT}, tasks=list(REAL_WORLD_TASKS),
                         trials=trials * args.workers, workers=args.workers,
                         store_url=f"sqlite:///{tmp}/bench.db", video_dir=tmp,
                         keep_videos="failures")
        t0 = time.perf_counter()
        df = evaluate(cfg, progress=False)
        minutes = (time.perf_counter() - t0) / 60
    per_min = len(df) / minutes
    return {
        "eval.episodes_per_min": per_min,
        "eval.workers": float(args.workers),
        "eval.uses_checkpoint": float(ckpt is not None),
        "eval.real_world_protocol_min": 2 * 5 * 20 * 2 / per_min,
    }


def bench_checkpoint(root: Path) -> str | None:
    for path in sorted(root.glob("checkpoints/*.safetensors")):
        try:
            if checkpoint.read_sidecar(path)["stage"] == Stage.BEHAVIOR_CLONING:
                return str(path)
        except TapError:
            continue
    return None
