"""Benchmarks of training throughput against a matmul peak measured in the same run."""

from __future__ import annotations

import statistics
import tempfile
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from tap_core.bench import BenchOptions
from tap_core.data.episode import Episode, write_episode
from tap_core.model import PatchEmbed, TapConfig, TapPolicy, coord_channels
from tap_core.train import TrainConfig, setup, train_step


# ----------------------------------------------------------------------------- bench
def bench(args: BenchOptions) -> dict[str, float]:
    """train.samples_per_s (Stage 1, default config, batch 64), FLOPs, peak fraction, the
    trainer's own loop, and phi's first layer as a convolution against PatchEmbed."""
    torch.manual_seed(0)
    policy = TapPolicy(TapConfig())
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3, weight_decay=0.05)
    b, size = 64, policy.cfg.image_size
    def frames():  # channels-last (B, 3, H, W), the layout the trainer's batches have
        return torch.rand(b, size, size, 3).permute(0, 3, 1, 2)

    obs, nxt, act = frames(), frames(), torch.rand(b, 7)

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
    loop = _loop_samples_per_s(n)
    conv_ms, embed_ms = _patch_embed_ms(3 if args.quick else 10)
    return {
        "train.samples_per_s": samples_per_s,
        "train.flops_per_sample": flops_per_sample,
        "train.achieved_gflops": flops_per_sample * samples_per_s / 1e9,
        "train.matmul_gflops": matmul_flops / 1e9,
        "train.peak_fraction": flops_per_sample * samples_per_s / matmul_flops,
        "train.loop_samples_per_s": loop,
        "train.loop_peak_fraction": flops_per_sample * loop / matmul_flops,
        "train.first_layer_conv_ms": conv_ms,
        "train.first_layer_patch_embed_ms": embed_ms,
        "train.first_layer_speedup": conv_ms / embed_ms,
    }


def _patch_embed_ms(rounds: int) -> tuple[float, float]:
    """Forward + backward ms of phi's first layer and its GroupNorm on a Stage 1 batch (128
    channels-last frames): nn.Conv2d over [image * 2 - 1 ; x ; y] (the layer as it was) and
    PatchEmbed with the same weights, interleaved round by round; medians."""
    torch.manual_seed(0)
    embed, conv = PatchEmbed(32, 128), torch.nn.Conv2d(5, 32, 4, stride=4)
    conv.load_state_dict(embed.state_dict())
    norm = torch.nn.GroupNorm(4, 32)
    images = torch.rand(128, 128, 128, 3).permute(0, 3, 1, 2)
    coords = coord_channels(128).expand(128, -1, -1, -1)
    layers = {"conv": lambda: conv(torch.cat([images * 2 - 1, coords], dim=1)),
              "embed": lambda: embed(images)}
    times: dict[str, list[float]] = {name: [] for name in layers}
    for _ in range(rounds + 1):  # the first round warms up
        for name, layer in layers.items():
            t0 = time.perf_counter()
            norm(layer()).sum().backward()
            times[name].append(1000 * (time.perf_counter() - t0))
    return statistics.median(times["conv"][1:]), statistics.median(times["embed"][1:])


def _loop_samples_per_s(n: int) -> float:
    """Samples/s of `tap_core.train.train_step` itself (batches read from compressed episodes
    on disk, the experiment's augmentation, lr schedule, clipping, the trainer's optimiser) at
    the default config, Stage 1."""
    gen = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(4):
            frames = gen.integers(0, 256, (61, 128, 128, 3), dtype=np.uint8)
            write_episode(tmp, Episode(frames, gen.uniform(-1, 1, (60, 7)),
                                       np.zeros((61, 8))), name=f"ep{i}")
        cfg = TrainConfig(data=[tmp], out=f"{tmp}/run", steps=n + 3, eval_every=10**6,
                          val_fraction=0.0, augment=True)
        session = setup(cfg)
        for step in range(3):
            train_step(session, step)
        t0 = time.perf_counter()
        for step in range(3, n + 3):
            train_step(session, step)
        return n * cfg.batch_size / (time.perf_counter() - t0)
