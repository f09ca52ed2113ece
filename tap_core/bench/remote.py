"""`tap bench` entry of served policies (the openpi protocol) and black-box attention.

remote.step_ms / remote.local_step_ms: one action of the fixture Stage 2 policy, served by
`tap serve` over loopback and in process (median of interleaved calls).
remote.step_latency_ratio: the first over the second, measured side by side.
remote.episodes_per_min: rollouts of the served policy in the standard carrot scene.
remote.occlusion_s_per_map / remote.occlusion_queries_per_map: one 128 px occlusion map
(16 px window, stride 8) of the in-process policy.
"""

from __future__ import annotations

import os
import statistics
import time
from pathlib import Path

import numpy as np

from tap_core.attention.occlusion import occlusion
from tap_core.bench import BenchOptions
from tap_core.checkpoint import load
from tap_core.evaluation.rollout import PolicyAgent, rollout
from tap_core.policies import NativePolicy
from tap_core.policies.remote import RemotePolicy
from tap_core.policies.serve import serving
from tap_core.sim import make_env

FIXTURE = Path(__file__).resolve().parents[2] / "fixtures" / "checkpoints" / "stage2.safetensors"
TEXT = "put the carrot on the plate"


def _median_ms(fn, n: int) -> float:
    times = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def bench(args: BenchOptions) -> dict[str, float]:
    """Measure a served policy beside the same policy in process."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    quick = bool(args.quick)
    local = NativePolicy(load(FIXTURE))
    frame = np.random.default_rng(0).integers(0, 256, (1, 128, 128, 3), dtype=np.uint8)
    out: dict[str, float] = {}
    with serving(local) as url:
        remote = RemotePolicy(url)
        served, here = [], []
        for _ in range(3 if quick else 10):  # interleaved rounds: the same load on both
            served.append(_median_ms(lambda: remote.predict(frame, instruction=TEXT), 10))
            here.append(_median_ms(lambda: local.predict(frame, instruction=[TEXT]), 10))
        out["remote.step_ms"] = round(statistics.median(served), 2)
        out["remote.local_step_ms"] = round(statistics.median(here), 2)
        out["remote.step_latency_ratio"] = round(out["remote.step_ms"]
                                                 / out["remote.local_step_ms"], 3)
        agent = PolicyAgent(f"remote:{url}")
        env = make_env("put_carrot_on_plate", seed=0)
        episodes = 1 if quick else 3
        t = time.perf_counter()
        for seed in range(episodes):
            rollout(env, agent, seed=seed)
        out["remote.episodes_per_min"] = round(60 * episodes / (time.perf_counter() - t), 2)
    maps = occlusion(local, frame, instruction=TEXT)
    out["remote.occlusion_s_per_map"] = round(maps.seconds / len(maps.maps), 2)
    out["remote.occlusion_queries_per_map"] = maps.queries_per_map
    return out
