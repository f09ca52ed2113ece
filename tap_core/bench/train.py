"""Benchmarks of training throughput against a matmul peak measured in the same run."""

from __future__ import annotations

import time

import torch

from tap_core.bench import BenchOptions
from tap_core.model import TapConfig, TapPolicy


# ----------------------------------------------------------------------------- bench
def bench(args: BenchOptions) -> dict[str, float]:
    """train.samples_per_s (Stage 1, default config, batch 64), FLOPs, peak fraction."""
    from torch.utils.flop_counter import FlopCounterMode

    torch.manual_seed(0)
    policy = TapPolicy(TapConfig())
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3, weight_decay=0.05)
    b, size = 64, policy.cfg.image_size
    obs, nxt, act = torch.rand(b, 3, size, size), torch.rand(b, 3, size, size), torch.rand(b, 7)

    def step():
        loss = torch.nn.functional.mse_loss(policy(obs, next_obs=nxt), act)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()

    with FlopCounterMode(display=False) as counter:
        loss = torch.nn.functional.mse_loss(policy(obs, next_obs=nxt), act)
        loss.backward()
    flops_per_sample = counter.get_total_flops() / b
    for _ in range(3):
        step()
    n = 5 if args.quick else 20
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    samples_per_s = n * b / (time.perf_counter() - t0)
    a, c = torch.rand(1024, 1024), torch.rand(1024, 1024)
    for _ in range(3):
        a @ c
    reps = 10 if args.quick else 30
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ c
    matmul_flops = reps * 2 * 1024**3 / (time.perf_counter() - t0)
    return {
        "train.samples_per_s": samples_per_s,
        "train.flops_per_sample": flops_per_sample,
        "train.achieved_gflops": flops_per_sample * samples_per_s / 1e9,
        "train.matmul_gflops": matmul_flops / 1e9,
        "train.peak_fraction": flops_per_sample * samples_per_s / matmul_flops,
    }
