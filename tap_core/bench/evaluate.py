"""Benchmarks of evaluation throughput."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from tap_core import checkpoint
from tap_core.bench import BenchOptions
from tap_core.errors import TapError
from tap_core.evaluation.protocol import EXPERT, REAL_WORLD_TASKS, EvalConfig
from tap_core.evaluation.runner import evaluate
from tap_core.model import Stage
from tap_core.workspace import workspace_dir


# ----------------------------------------------------------------------------- bench
def bench(args: BenchOptions) -> dict[str, float]:
    """eval.episodes_per_min with N workers (scripted expert on carrot + pumpkin) and the
    projected wall time of the real-world protocol (2 tasks x 5 scenarios x 20 x 2 models)."""
    ckpt = bench_checkpoint(workspace_dir())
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
