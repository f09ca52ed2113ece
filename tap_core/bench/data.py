"""Benchmarks of the episode store: bytes on disk per robot-hour and batch decoding cost."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from tap_core.bench import BenchOptions
from tap_core.data.batches import get_batch
from tap_core.data.collect import plan_play
from tap_core.data.datasets import InverseDynamicsDataset
from tap_core.data.episode import list_episodes, read_episode, write_episode
from tap_core.data.play import NullProgress, PlayConfig, play_scenes, run_session
from tap_core.model import Stage


def bench(args: BenchOptions) -> dict[str, float]:
    """`data.mb_per_robot_hour` of freshly played episodes as written by default (zstd), beside
    the same episodes as version 1 .npy (`data.mb_per_robot_hour_npy`), and the time to
    assemble a Stage 1 batch of 64 from each with nothing decoded yet (`data.batch_ms_*`)."""
    cfg = PlayConfig(reset_every=2 if args.quick else 6)
    with tempfile.TemporaryDirectory() as tmp:
        zstd, npy = Path(tmp) / "zstd", Path(tmp) / "npy"
        job = plan_play(cfg.reset_every * cfg.episode_seconds / 3600, 0, cfg, play_scenes(cfg))[0]
        run_session(job, cfg, 0, str(zstd), NullProgress())
        for path in list_episodes(zstd):
            write_episode(npy, read_episode(path, mmap=False), name=path.name, storage="npy")
        episodes = [read_episode(p) for p in list_episodes(zstd)]
        robot_hours = sum(ep.num_steps / ep.control_hz for ep in episodes) / 3600
        out = {"data.mb_per_robot_hour": _megabytes(zstd) / robot_hours,
               "data.mb_per_robot_hour_npy": _megabytes(npy) / robot_hours}
        out["data.compression_ratio"] = out["data.mb_per_robot_hour_npy"] / out[
            "data.mb_per_robot_hour"]
        out.update(_batch_ms(zstd, npy, 3 if args.quick else 10))
    return out


def _megabytes(root: Path) -> float:
    return sum(f.stat().st_size for f in root.rglob("*") if f.is_file()) / 1e6


def _batch_ms(zstd: Path, npy: Path, reps: int) -> dict[str, float]:
    """ms per Stage 1 batch of 64 (frames as uint8), the two storages interleaved; the zstd
    dataset gets no cache, so every chunk decodes (the worst case of a dataset >> memory)."""
    sets = {"zstd": InverseDynamicsDataset(zstd, cache_mb=0),
            "npy": InverseDynamicsDataset(npy)}
    total = dict.fromkeys(sets, 0.0)
    gen = np.random.default_rng(0)
    for _ in range(reps):
        for name, ds in sets.items():
            idx = gen.integers(0, len(ds), 64)
            t0 = time.perf_counter()
            get_batch(ds, idx, Stage.INVERSE_DYNAMICS)
            total[name] += time.perf_counter() - t0
    return {f"data.batch_ms_{k}": 1e3 * v / reps for k, v in total.items()}
