"""Benchmarks of training throughput against a matmul peak measured in the same run."""

from __future__ import annotations

import itertools
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from tap_core.allocator import VARIABLE, keep_freed_memory
from tap_core.bench import HERE, BenchOptions, base_tree, in_tree
from tap_core.data.episode import Episode, write_episode
from tap_core.model import MapGELU, PatchEmbed, TapConfig, TapPolicy, coord_channels
from tap_core.parallel import THREAD_VARS, torch_threads
from tap_core.train import (
    TrainConfig,
    make_optimizer,
    prefetches,
    setup,
    step_batch,
    step_batches,
    train_step,
)


# ----------------------------------------------------------------------------- bench
def bench(args: BenchOptions) -> dict[str, float]:
    """train.samples_per_s (Stage 1, default config, batch 64), FLOPs, peak fraction, the
    trainer's own loop with and without prefetching (alone, and beside a second training
    process), phi's first layer as a convolution against PatchEmbed, and the trainer's step in
    fresh processes: with and without `tap_core.allocator`, and beside a base tree's (--base)."""
    keep_freed_memory()  # as the trainer runs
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
    loops = _loop_figures(*((3, 3) if args.quick else (5, 6)))
    loop = loops["train.loop_samples_per_s"]
    conv_ms, embed_ms = _patch_embed_ms(3 if args.quick else 10)
    layouts = _layout_figures(3 if args.quick else 8)
    children = _child_figures(base_tree(args), *((2, 5) if args.quick else (3, 10)))
    bound = _step_bound(matmul_flops, 2 if args.quick else 5)
    return {
        "train.samples_per_s": samples_per_s,
        "train.flops_per_sample": flops_per_sample,
        "train.achieved_gflops": flops_per_sample * samples_per_s / 1e9,
        "train.matmul_gflops": matmul_flops / 1e9,
        "train.peak_fraction": flops_per_sample * samples_per_s / matmul_flops,
        **loops,
        "train.loop_peak_fraction": flops_per_sample * loop / matmul_flops,
        "train.first_layer_conv_ms": conv_ms,
        "train.first_layer_patch_embed_ms": embed_ms,
        "train.first_layer_speedup": conv_ms / embed_ms,
        **layouts,
        **bound,
        **children,
    }


def _stage_step(policy: TapPolicy, stage: str, b: int = 64):
    """One optimiser step of `policy` on a fixed random batch of `stage`, with the trainer's
    optimiser and clipping."""
    opt = make_optimizer(list(policy.parameters()), TrainConfig(data=["-"]))
    size = policy.cfg.image_size
    obs = torch.rand(b, size, size, 3).permute(0, 3, 1, 2)  # channels-last, as batches are
    goal = ({"next_obs": torch.rand(b, size, size, 3).permute(0, 3, 1, 2)} if stage == "stage1"
            else {"instruction_ids": policy.vocab.encode(["put the carrot"] * b, 16)})
    target = torch.rand(b, 7)

    def step():
        loss = torch.nn.functional.mse_loss(policy(obs, **goal), target)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
    return step


def contiguous_phi(policy: TapPolicy) -> TapPolicy:
    """`policy` with phi in the layout before channels-last (contiguous weights, PatchEmbed's
    output made contiguous): the same math, for timing the two side by side."""
    policy.phi.to(memory_format=torch.contiguous_format)
    embed = policy.phi.stem[0]
    embed.forward = lambda images: PatchEmbed.forward(embed, images).contiguous()
    return policy


def aten_gelu_phi(policy: TapPolicy) -> TapPolicy:
    """`policy` with phi's GELUs as plain nn.GELU on the channels-last maps (ATen's kernel for
    that layout, as phi ran before MapGELU): the same math, for timing side by side."""
    for module in policy.phi.modules():
        for name, child in module.named_children():
            if isinstance(child, MapGELU):
                setattr(module, name, torch.nn.GELU())
    return policy


LAYOUTS = {"channels_last": lambda p: p, "contiguous": contiguous_phi,
           "aten_gelu": aten_gelu_phi}


def _layout_figures(rounds: int) -> dict[str, float]:
    """ms per optimiser step (batch 64, default config) of phi as built (channels-last, its
    GELUs on the (B, h, w, C) view), contiguous (`contiguous_phi`: the layout before
    channels-last) and channels-last with ATen's GELU (`aten_gelu_phi`), Stage 1 and Stage 2,
    interleaved round by round after one untimed round; medians, and the speedup of phi as
    built over each."""
    out: dict[str, float] = {}
    for stage in ("stage1", "stage2"):
        torch.manual_seed(0)
        steps = {name: _stage_step(make(TapPolicy(TapConfig())), stage)
                 for name, make in LAYOUTS.items()}
        times: dict[str, list[float]] = {name: [] for name in steps}
        for _ in range(rounds + 1):
            for name, step in steps.items():
                t0 = time.perf_counter()
                step()
                times[name].append(1000 * (time.perf_counter() - t0))
        ms = {name: statistics.median(t[1:]) for name, t in times.items()}
        out |= {f"train.{stage}_{name}_ms": v for name, v in ms.items()}
        out[f"train.{stage}_channels_last_speedup"] = ms["contiguous"] / ms["channels_last"]
        out[f"train.{stage}_map_gelu_speedup"] = ms["aten_gelu"] / ms["channels_last"]
    return out


OP_CLASSES = {  # torch.profiler op names -> the class the step's bound is reckoned by
    "conv": ("aten::mkldnn_convolution", "aten::convolution_backward"),
    "matmul": ("aten::mm", "aten::addmm", "aten::bmm",
               "aten::_scaled_dot_product_flash_attention_for_cpu",
               "aten::_scaled_dot_product_flash_attention_for_cpu_backward"),
}
OPTIMIZER_OPS = ("aten::_fused_adamw", "aten::_foreach_")  # prefixes of the optimiser's ops
# the trainer's stages as the experiment trains them: (TrainConfig.stage, torch threads; None: the
# bench's own)
CHILD_STAGES = {"stage1": ("inverse_dynamics", None), "stage2": ("behavior_cloning", 1)}
GELU_OPS = ("aten::gelu", "aten::gelu_backward")  # erf per element: compute, fused or not


def _step_bound(matmul_flops: float, n: int) -> dict[str, float]:
    """What bounds a Stage 1 step's peak fraction, from torch.profiler over n steps (after
    two untimed) and FLOPs by op: each class's share of the step's time, the convolutions'
    and matmuls' own GFLOP/s as a fraction of the matmul peak measured in this run, and the
    peak fraction the step would reach if everything but the convolutions took no time and
    the matmuls ran at the peak (`peak_fraction_bound_convs`: the bound oneDNN's
    convolutions set) or if only the memory-bound rest took its measured time and the rest
    ran at the peak (`peak_fraction_bound_memory`)."""
    torch.manual_seed(0)
    policy = TapPolicy(TapConfig())
    step = _stage_step(policy, "stage1")
    for _ in range(2):
        step()
    with FlopCounterMode(display=False) as counter:
        step()
    flops = counter.get_flop_counts()["Global"]
    conv_flops = sum(v for k, v in flops.items() if "convolution" in str(k))
    total_flops = sum(flops.values())
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        for _ in range(n):
            step()
        wall = (time.perf_counter() - t0) / n
    self_s = _self_seconds(prof, n)
    total_s = sum(self_s.values())
    spent = {name: sum(self_s.get(op, 0.0) for op in ops) for name, ops in OP_CLASSES.items()}
    spent["optimizer"] = sum(t for op, t in self_s.items() if op.startswith(OPTIMIZER_OPS))
    spent["other"] = total_s - sum(spent.values())
    conv_rate = conv_flops / spent["conv"]
    mm_rate = (total_flops - conv_flops) / spent["matmul"]
    ideal = total_flops / matmul_flops  # s per step at the peak
    return {
        "train.profiled_step_ms": 1000 * wall,
        **{f"train.{name}_share": t / total_s for name, t in spent.items()},
        "train.conv_flop_share": conv_flops / total_flops,
        "train.conv_peak_fraction": conv_rate / matmul_flops,
        "train.matmul_peak_fraction": mm_rate / matmul_flops,
        "train.peak_fraction_bound_convs": ideal / (
            conv_flops / conv_rate + (total_flops - conv_flops) / matmul_flops),
        "train.peak_fraction_bound_memory": ideal / (ideal + spent["other"]
                                                     + spent["optimizer"]),
    }


def _self_seconds(prof, n: int) -> dict[str, float]:
    """Self CPU seconds per step by op name, from a torch.profiler run over n steps."""
    return {e.key: e.self_cpu_time_total / 1e6 / n for e in prof.key_averages()}


def _bench_session(root: str, out: str, stage: str = "inverse_dynamics"):
    """A trainer's session over the episodes in `root` (`write_random_episodes`), as the
    bench times it: the default config, augmented, every transition for training, no
    validation or checkpoint within reach."""
    return setup(TrainConfig(data=[root], out=out, steps=10**6, eval_every=10**6,
                             val_fraction=0.0, augment=True, stage=stage))


def step_shares(n: int) -> dict[str, tuple[float, float]]:
    """What any fusion of the trainer's step could leave of it, by stage: the share of
    `train_step`'s profiled time (default config, its augmented batch read from compressed
    episodes in turn) in the convolutions, matmuls and attention, and with phi's and
    f_theta's GELUs too, over n steps after three untimed. Everything else (normalisation,
    FiLM, copies, adds, the data path, the optimiser) is memory-bound: a fused kernel could
    at best remove it. Stage 1 at this process's threads, Stage 2 at one (CHILD_STAGES: as
    the experiment trains each)."""
    out: dict[str, tuple[float, float]] = {}
    with tempfile.TemporaryDirectory() as root:
        write_random_episodes(root)
        for stage, (trainer_stage, threads) in CHILD_STAGES.items():
            with torch_threads(threads or torch.get_num_threads()):
                s = _bench_session(root, f"{root}/{stage}", trainer_stage)
                for step in range(3):
                    train_step(s, step)
                with profile(activities=[ProfilerActivity.CPU]) as prof:
                    for step in range(3, 3 + n):
                        train_step(s, step)
            self_s = _self_seconds(prof, n)
            kernels = sum(self_s.get(op, 0.0) for ops in OP_CLASSES.values() for op in ops)
            gelu = sum(self_s.get(op, 0.0) for op in GELU_OPS)
            total = sum(self_s.values())
            out[stage] = (kernels / total, (kernels + gelu) / total)
    return out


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


LOOP_MODES = ("step_alone", "loop", "loop_prefetch")  # what _loop_rates times, in turn


def write_random_episodes(root: str) -> None:
    """4 compressed episodes of 61 random 128 px frames (noise: zstd's slowest case), each
    with an instruction (Stage 2 trains on them too)."""
    gen = np.random.default_rng(0)
    for i in range(4):
        frames = gen.integers(0, 256, (61, 128, 128, 3), dtype=np.uint8)
        write_episode(root, Episode(frames, gen.uniform(-1, 1, (60, 7)), np.zeros((61, 8)),
                                    instruction="put the carrot on the plate"), name=f"ep{i}")


def _loop_rates(root: str, rounds: int, n: int) -> dict[str, float]:
    """Median samples/s of `tap_core.train.train_step` at the default config, Stage 1,
    augmented, over `rounds` interleaved rounds of n timed steps (after one untimed) of each
    of LOOP_MODES: step_alone (one batch prepared beforehand: the step without its data
    path), loop (each batch read from the compressed episodes and augmented in turn) and
    loop_prefetch (the same batches prepared ahead on the trainer's background thread)."""
    session = _bench_session(root, f"{root}/run")
    fixed = step_batch(session, 0)
    for step in range(3):
        train_step(session, step)
    rates: dict[str, list[float]] = {mode: [] for mode in LOOP_MODES}
    first = 3
    for _ in range(rounds):
        for mode in LOOP_MODES:
            steps = range(first, first + n + 1)
            first = steps.stop
            with step_batches(session, steps, prefetch=mode == "loop_prefetch") as batches:
                source = (itertools.repeat(fixed, len(steps)) if mode == "step_alone"
                          else batches)
                for step, batch in zip(steps, source, strict=True):
                    if step == steps.start + 1:
                        t0 = time.perf_counter()
                    train_step(session, step, batch)
            rates[mode].append(n * session.cfg.batch_size / (time.perf_counter() - t0))
    return {mode: statistics.median(values) for mode, values in rates.items()}


BUSY_TRAINER = """import sys
from tap_core.train import TrainConfig, run_training
run_training(TrainConfig(data=[sys.argv[1]], out=sys.argv[1] + "/busy", steps=10**6,
                         eval_every=10**6, val_fraction=0.0), progress=False)
"""


def _loop_figures(rounds: int, n: int) -> dict[str, float]:
    """The trainer's loop with and without prefetching beside its step alone (`_loop_rates`):
    as `tap bench` runs (its threads), and as the experiment trains its policies, two
    single-threaded training processes side by side (`loaded`: the second one is a real
    `run_training` at the default config, started first and killed after). The trainer's own
    loop is the mode `prefetches` picks at each setting's threads."""
    default = TrainConfig(data=["-"])
    with tempfile.TemporaryDirectory() as root:
        write_random_episodes(root)
        quiet = _loop_rates(root, rounds, n)
        quiet["trainer"] = quiet["loop_prefetch" if prefetches(default) else "loop"]
        env = {**os.environ, **{k: "1" for k in THREAD_VARS}}
        busy = subprocess.Popen([sys.executable, "-c", BUSY_TRAINER, root], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                cwd=HERE)
        try:
            busy.stdout.readline()  # "[train] ...": set up, stepping from here on
            time.sleep(2.0)
            if busy.poll() is not None:
                raise RuntimeError(f"the busy training process exited ({busy.returncode})")
            with torch_threads(1):
                loaded = _loop_rates(root, rounds, n)
                loaded["trainer"] = loaded["loop_prefetch" if prefetches(default) else "loop"]
        finally:
            busy.kill()
            busy.wait()
    return loop_figures(quiet, loaded)


STEP_CHILD = """import json, resource, sys, tempfile, time
import torch
from tap_core.train import TrainConfig, setup, train_step
root, stage, threads, n = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
torch.set_num_threads(threads)
with tempfile.TemporaryDirectory() as out:
    s = setup(TrainConfig(data=[root], out=out, steps=10**6, eval_every=10**6,
                          val_fraction=0.0, augment=True, stage=stage))
    for step in range(3):
        train_step(s, step)
    faults, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
    for step in range(3, 3 + n):
        train_step(s, step)
    ms = 1000 * (time.perf_counter() - t0) / n
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / n
print(json.dumps({"ms": ms, "faults": faults}))
"""


def _child_figures(base: Path | None, rounds: int, n: int) -> dict[str, float]:
    """ms and page faults per `train_step` (default config, augmented, batch 64) in a fresh
    process each: Stage 1 at the bench's threads and Stage 2 at one (as the experiment trains
    its policies), this tree as it runs, this tree with glibc's own malloc settings
    (TAP_MALLOC=glibc: `tap_core.allocator` off), and with `base` the base tree's code;
    interleaved round by round, medians."""
    variants = {"tuned": (HERE, {VARIABLE: ""}), "glibc": (HERE, {VARIABLE: "glibc"})}
    if base is not None:
        variants["base"] = (base, {VARIABLE: ""})
    runs: dict[tuple[str, str], list[dict]] = {}
    with tempfile.TemporaryDirectory() as root:
        write_random_episodes(root)
        for _ in range(rounds):
            for name, (tree, env) in variants.items():
                for stage, (trainer_stage, threads) in CHILD_STAGES.items():
                    args = [root, trainer_stage, str(threads or torch.get_num_threads()), str(n)]
                    runs.setdefault((name, stage), []).append(
                        in_tree(tree, STEP_CHILD, args, env))
    out: dict[str, float] = {}
    for (name, stage), values in runs.items():
        suffix = "" if name == "tuned" else f"_{name}"
        out[f"train.{stage}_step_ms{suffix}"] = statistics.median(v["ms"] for v in values)
        out[f"train.{stage}_faults_per_step{suffix}"] = statistics.median(
            v["faults"] for v in values)
    for stage in CHILD_STAGES:
        ms = out[f"train.{stage}_step_ms"]
        out[f"train.{stage}_allocator_speedup"] = out[f"train.{stage}_step_ms_glibc"] / ms
        if base is not None:
            out[f"train.{stage}_base_speedup"] = out[f"train.{stage}_step_ms_base"] / ms
    return out


def loop_figures(quiet: dict[str, float], loaded: dict[str, float]) -> dict[str, float]:
    """Bench figures from `_loop_rates` alone and loaded; each ratio is of figures named, and
    `loop_ratio` / `loop_loaded_ratio` are of the trainer's own loop (its "trainer" rate: the
    mode it runs at that setting's threads) over the step alone."""
    return {
        "train.step_alone_samples_per_s": quiet["step_alone"],
        "train.loop_samples_per_s": quiet["loop"],
        "train.loop_prefetch_samples_per_s": quiet["loop_prefetch"],
        "train.prefetch_speedup": quiet["loop_prefetch"] / quiet["loop"],
        "train.loop_prefetch_ratio": quiet["loop_prefetch"] / quiet["step_alone"],
        "train.loaded_step_alone_samples_per_s": loaded["step_alone"],
        "train.loaded_loop_samples_per_s": loaded["loop"],
        "train.loaded_loop_prefetch_samples_per_s": loaded["loop_prefetch"],
        "train.loaded_prefetch_speedup": loaded["loop_prefetch"] / loaded["loop"],
        "train.loop_prefetch_loaded_ratio": loaded["loop_prefetch"] / loaded["step_alone"],
        "train.loop_ratio": quiet["trainer"] / quiet["step_alone"],
        "train.loop_loaded_ratio": loaded["trainer"] / loaded["step_alone"],
    }
