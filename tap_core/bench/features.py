"""Feature-dictionary speed: the fixture dictionaries (`fixtures/features/`, what `tap features
train` kept) encoding one step's rows of each layer, as a per-step detector or the Features
page would (`features.encode_ms_per_step.<model>.<layer>`; phi_map is 256 rows a step), and
the policy's forward with a feature's steering hook against without it
(`features.steer_overhead_ms`, Stage 2 on one 128 px frame)."""

from __future__ import annotations

import time

import numpy as np
import torch

from tap_core import checkpoint
from tap_core.bench import BenchOptions
from tap_core.features.layers import LAYERS, capture, edited, forward
from tap_core.features.sae import load_sae
from tap_core.workspace import FIXTURES

FOLDER = FIXTURES / "features"
MODEL, CHECKPOINT = "tap_stage2", FIXTURES / "checkpoints" / "stage2.safetensors"


def _median_ms(fn, rounds: int) -> float:
    fn()
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1000)


def bench(opts: BenchOptions) -> dict[str, float]:
    """Encode ms per step for each layer of the fixture Stage 2's dictionaries, and the
    steering hook's overhead on the policy's forward."""
    rounds = 5 if opts.quick else 50
    policy = checkpoint.load(CHECKPOINT).eval()
    obs = torch.rand(1, 3, 128, 128, generator=torch.Generator().manual_seed(0))
    goal = ["put the carrot on the plate"]
    rows, _ = capture(policy, obs, goal)
    out = {}
    for layer in LAYERS:
        sae, _ = load_sae(FOLDER / MODEL / f"{layer}.safetensors")
        x = rows[layer].reshape(-1, rows[layer].shape[-1]).float()
        with torch.no_grad():
            out[f"features.encode_ms_per_step.{MODEL}.{layer}"] = _median_ms(
                lambda s=sae, x=x: s.encode(x), rounds)
    sae, _ = load_sae(FOLDER / MODEL / "readout.safetensors")
    vec = sae.direction(0)
    plain = _median_ms(lambda: forward(policy, obs, goal), rounds)

    def steered():
        with edited(policy, "readout", lambda r: r + vec):
            forward(policy, obs, goal)
    out["features.forward_ms"] = plain
    out["features.steer_overhead_ms"] = _median_ms(steered, rounds) - plain
    return out
