"""Replays a labeller waits for: a stored 60-step failure at 384 px from both cameras, restored
from its stored states with the policy's agreement measured as the page does
(`replay.s_per_episode_384`), beside the same episode simulated again from its stored actions
(what a trace without states falls back to) in one run, and the camera frame rate."""

from __future__ import annotations

import dataclasses
import shutil
import tempfile
import time
from pathlib import Path

from tap_core.bench import BenchOptions
from tap_core.evaluation.replay.config import DEFAULT_SIZE, ReplayConfig
from tap_core.evaluation.replay.simulation import compose, simulate
from tap_core.evaluation.replay.source import replay_source
from tap_core.sim.overlays import Overlays
from tap_core.store import LabelStore
from tap_core.video import write_mp4
from tap_core.workspace import FIXTURES

EPISODE = 67  # a fixture failure: tap_stage2, carrot on plate, background, 60 steps


def _timed(src, cfg: ReplayConfig):
    t0 = time.perf_counter()
    replay = simulate(src, cfg)
    return replay, time.perf_counter() - t0


def bench(opts: BenchOptions) -> dict[str, float]:
    """`replay.s_per_episode_384` (restore + render both cameras + the policy's agreement, no
    segmentation), the same without the policy, the episode simulated from its stored actions
    instead, `replay.render_fps_384`, H.264 of both MP4s, and (not with --quick) the episode
    with segmentation."""
    with tempfile.TemporaryDirectory() as tmp:  # a copy: the fixtures stay untouched
        shutil.copy2(FIXTURES / "results.db", Path(tmp) / "results.db")
        store = LabelStore(f"sqlite:///{Path(tmp) / 'results.db'}", read_only=True)
        try:
            episode = store.episode(EPISODE)
        finally:
            store.close()
    src = replay_source(episode, [FIXTURES])
    stateless = dataclasses.replace(src, trace=dataclasses.replace(src.trace, states=None,
                                                                   scene=None))
    simulate(src, ReplayConfig(size=128))  # loads the checkpoint, as a page's first open does
    plain = ReplayConfig(size=DEFAULT_SIZE, segmentation=False)
    rounds = 1 if opts.quick else 2
    restore, bare, resim = [], [], []
    for _ in range(rounds):  # interleaved, so a load on the machine hits each alike
        replay, seconds = _timed(src, plain)
        restore.append(seconds)
        bare.append(_timed(src, dataclasses.replace(plain, agreement=False))[1])
        resim.append(_timed(stateless, plain)[1])
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for camera in replay.frames:
            frames = compose(replay, camera, Overlays(arrow=True, gripper=True))
            write_mp4(Path(tmp) / f"{camera}.mp4", frames, preset="veryfast")
    encode = time.perf_counter() - t1
    frames = sum(len(f) for f in replay.frames.values())
    out = {
        "replay.s_per_episode_384": round(min(restore), 3),
        "replay.s_per_episode_384_no_policy": round(min(bare), 3),
        "replay.s_per_episode_384_resimulated": round(min(resim), 3),
        "replay.restore_speedup": round(min(resim) / min(restore), 2),
        "replay.render_fps_384": round(frames / replay.timings["render_s"], 1),
        "replay.policy_s_384": round(replay.timings["policy_s"], 3),
        "replay.render_s_384": round(replay.timings["render_s"], 3),
        "replay.encode_s_384": round(encode, 3),
    }
    if not opts.quick:  # the target outline needs segmentation: one more render per frame
        out["replay.s_per_episode_384_seg"] = round(
            _timed(src, ReplayConfig(size=DEFAULT_SIZE, segmentation=True))[1], 3)
    return out
