"""Benchmarks of random-play collection."""

from __future__ import annotations

import tempfile
import time

import numpy as np

from tap_core.bench import BenchOptions
from tap_core.data.collect import plan_play
from tap_core.data.play import (
    NullProgress,
    PlayConfig,
    play_scenes,
    run_session,
    warm_worker,
)
from tap_core.parallel import process_pool


def bench(args: BenchOptions) -> dict[str, float]:
    """`play.robot_hours_per_hour`: robot-hours of 25 Hz play (recorded, downsampled and
    written at 5 Hz) generated per wall-clock hour with args.workers worker processes.

    Workers are started and warmed up (sim imported, GL context made) before the clock
    starts, as their start-up is negligible over a real collection of hours."""
    workers = max(1, int(args.workers))
    per_session = 2 if args.quick else 6
    cfg = PlayConfig(reset_every=per_session)
    hours = 2 * workers * per_session * cfg.episode_seconds / 3600
    with tempfile.TemporaryDirectory() as out:
        jobs = plan_play(hours, 0, cfg, play_scenes(cfg))
        with process_pool(workers) as pool:
            list(pool.map(warm_worker, [1.0] * workers))
            t0 = time.perf_counter()
            futures = [pool.submit(run_session, j, cfg, 0, out, NullProgress()) for j in jobs]
            stats = [ep for f in futures for ep in f.result()]
            wall = time.perf_counter() - t0
    robot = sum(s["robot_seconds"] for s in stats)
    return {
        "play.robot_hours_per_hour": robot / wall,
        "play.workers": float(workers),
        "play.contact_share": float(np.mean([s["contact_share"] for s in stats])),
    }
