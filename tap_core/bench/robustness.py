"""Benchmarks of the perturbation page: live preview and side-by-side runs."""

from __future__ import annotations

import tempfile
import time

import numpy as np

from tap_core.bench import BenchOptions
from tap_core.bench.evaluate import bench_checkpoint
from tap_core.evaluation.grids import parse_sweep
from tap_core.evaluation.live import PREVIEW_SEQUENCE, LiveScene
from tap_core.evaluation.protocol import EXPERT, EvalConfig
from tap_core.evaluation.runner import run_sweep
from tap_core.sim import Perturbation
from tap_core.workspace import workspace_dir


def bench(args: BenchOptions) -> dict[str, float]:
    """perturb.preview_ms: apply a perturbation (camera / lighting / home / noise) to the live
    scene, reset and render the 128x128 observation and a 384x384 preview (target <= 50 ms);
    perturb.rebuild_ms: the same after a tablecloth change (recompile);
    perturb.sweep_episodes_per_min: a 3-point camera.azimuth sweep with `--workers`."""
    task = "put_carrot_on_plate"
    scene = LiveScene(task, Perturbation(), 0)
    scene.show(Perturbation(), 0)
    scene.preview()
    rounds = 5 if args.quick else 20
    times = []
    for i in range(rounds * len(PREVIEW_SEQUENCE)):
        p = Perturbation(**PREVIEW_SEQUENCE[i % len(PREVIEW_SEQUENCE)])
        t0 = time.perf_counter()
        scene.show(p, i % 7)
        scene.preview()
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    cloth = Perturbation(tablecloth="red_checker")
    LiveScene(task, cloth, 0).show(cloth, 0)
    rebuild = time.perf_counter() - t0
    ckpt = bench_checkpoint(workspace_dir())
    trials = args.workers * (1 if args.quick else 2)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = EvalConfig(models={"bench": ckpt or EXPERT}, tasks=["push_pumpkin_left"],
                            scenarios=list(parse_sweep("camera.azimuth=-10:10:10")),
                            overrides=parse_sweep("camera.azimuth=-10:10:10"), trials=trials,
                            workers=args.workers, store_url=f"sqlite:///{tmp}/bench.db",
                            video_dir=tmp, keep_videos="none")
        t0 = time.perf_counter()
        df = run_sweep(cfg, progress=False)
        minutes = (time.perf_counter() - t0) / 60
    return {"perturb.preview_ms": 1e3 * float(np.median(times)),
            "perturb.preview_p90_ms": 1e3 * float(np.percentile(times, 90)),
            "perturb.rebuild_ms": 1e3 * rebuild,
            "perturb.sweep_episodes_per_min": len(df) / minutes,
            "perturb.sweep_workers": float(args.workers),
            "perturb.sweep_uses_checkpoint": float(ckpt is not None)}
