"""Replays a labeller waits for: simulate and render a stored 60-step failure at 384 px from
both cameras (`replay.s_per_episode_384`, target at most 2 s) and the camera frame rate."""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

from tap_core.bench import BenchOptions
from tap_core.evaluation.replay import (
    DEFAULT_SIZE,
    ReplayConfig,
    compose,
    replay_source,
    simulate,
)
from tap_core.sim.overlays import Overlays
from tap_core.store import LabelStore
from tap_core.video import write_mp4
from tap_core.workspace import FIXTURES

EPISODE = 67  # a fixture failure: tap_stage2, carrot on plate, background, 60 steps


def bench(opts: BenchOptions) -> dict[str, float]:
    """`replay.s_per_episode_384` (simulate + render both cameras, checked against the trace,
    no segmentation), `replay.render_fps_384`, and the parts: simulation, rendering, H.264 of
    both MP4s, and the episode with the segmentation the target-outline overlay needs."""
    with tempfile.TemporaryDirectory() as tmp:  # a copy: the fixtures stay untouched
        shutil.copy2(FIXTURES / "results.db", Path(tmp) / "results.db")
        store = LabelStore(f"sqlite:///{Path(tmp) / 'results.db'}", read_only=True)
        try:
            episode = store.episode(EPISODE)
        finally:
            store.close()
    src = replay_source(episode, [FIXTURES])
    simulate(src, ReplayConfig(size=128))  # loads the checkpoint, as a page's first open does
    t0 = time.perf_counter()
    replay = simulate(src, ReplayConfig(size=DEFAULT_SIZE, segmentation=False))
    total = time.perf_counter() - t0
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for camera in replay.frames:
            frames = compose(replay, camera, Overlays(arrow=True, gripper=True))
            write_mp4(Path(tmp) / f"{camera}.mp4", frames, preset="veryfast")
    encode = time.perf_counter() - t1
    t2 = time.perf_counter()
    simulate(src, ReplayConfig(size=DEFAULT_SIZE, segmentation=True))
    with_seg = time.perf_counter() - t2
    frames = sum(len(f) for f in replay.frames.values())
    return {
        "replay.s_per_episode_384": round(total, 3),
        "replay.render_fps_384": round(frames / replay.timings["render_s"], 1),
        "replay.simulate_s_384": round(replay.timings["simulate_s"], 3),
        "replay.render_s_384": round(replay.timings["render_s"], 3),
        "replay.encode_s_384": round(encode, 3),
        "replay.s_per_episode_384_seg": round(with_seg, 3),
    }
