"""One trainer for both TAP stages and the Standard BC baseline.

Stage 1 (`inverse_dynamics`): predict a_t from (o_t, o_{t+1}) on every episode.
Stage 2 (`behavior_cloning` with `init_from` a Stage 1 checkpoint): predict a_t
from (o_t, instruction). Standard BC: `behavior_cloning` without `init_from`.

A training step is split into batch, forward + loss, and optimiser step. Batches
are drawn from a generator seeded by (seed, step, rank), so a resumed run sees
exactly the batches the uninterrupted run would have seen.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
import tyro
from tqdm import tqdm

from tap_core import checkpoint
from tap_core.allocator import keep_freed_memory
from tap_core.constants import CONTROL_HZ
from tap_core.data.batches import Prefetcher, get_batch, train_batch
from tap_core.data.datasets import (
    BehaviorCloningDataset,
    InverseDynamicsDataset,
    split_episodes,
)
from tap_core.errors import ConfigError
from tap_core.model import (
    POLICY_MODULES,
    Stage,
    TapConfig,
    TapPolicy,
    Vocabulary,
    action_bounds,
    initial_policy,
)
from tap_core.parallel import available_cores
from tap_core.resume import load_resume, metrics_until, save_resume
from tap_core.seeding import rng, torch_step_seed

STAGES = (Stage.INVERSE_DYNAMICS, Stage.BEHAVIOR_CLONING)  # what `tap train --stage` accepts

# `--model-config '{"d_model": 96}'`: one JSON object on the command line
_JSON_OBJECT = tyro.constructors.PrimitiveConstructorSpec(
    nargs=1, metavar="JSON", instance_from_str=lambda args: json.loads(args[0]),
    is_instance=lambda value: isinstance(value, dict),
    str_from_instance=lambda value: [json.dumps(value)],
)


@dataclass
class TrainConfig:
    """One training run (Stage 1, Stage 2 or Standard BC)."""

    stage: Literal[Stage.INVERSE_DYNAMICS, Stage.BEHAVIOR_CLONING] = Stage.INVERSE_DYNAMICS
    """inverse_dynamics (Stage 1) | behavior_cloning (Stage 2, Standard BC)"""
    data: list[str] = field(default_factory=list)  # dataset roots (folders holding episodes/)
    out: str = "runs/train"  # output folder: checkpoints, metrics.jsonl, resume state
    steps: int = 1000  # optimiser steps
    batch_size: int = 64  # samples per step and process
    lr: float = 1e-3  # peak learning rate (the paper's 5e-5 is for a pretrained 3B model)
    weight_decay: float = 0.05  # AdamW weight decay
    betas: tuple[float, float] = (0.9, 0.999)  # AdamW betas
    warmup_ratio: float = 0.05  # linear warm-up share of the steps, then cosine decay
    grad_clip: float = 1.0  # global grad-norm clip
    bf16: bool = False  # bf16 autocast
    seed: int = 0  # seeds model init, the validation split and every batch
    eval_every: int = 250  # K: validation loss, checkpoint and metrics line every K steps
    val_fraction: float = 0.1  # share of episodes held out for validation
    val_samples: int = 256  # validation transitions evaluated each time (fixed set)
    init_from: str | None = None  # checkpoint to start from (Stage 2 from Stage 1)
    reinit: tuple[str, ...] = ()
    """modules of init_from to start afresh, as a new model of this seed would (f_theta head:
    Stage 1's phi only)"""
    resume: bool = False  # continue from the latest checkpoint in `out`
    freeze_encoder: bool = False  # Stage 1 option: keep phi fixed
    augment: bool = True  # random shift + colour jitter on frames (as the experiment trains)
    prefetch: bool = True
    """prepare the next batches (decoding, sampling, augmentation) on a background thread while
    the current step runs, where a core is left for it (fewer torch threads than cores); the
    batches and the losses are the same either way (off: each batch is prepared in turn, on
    the training thread)"""
    model: Annotated[dict, _JSON_OBJECT, tyro.conf.arg(name="model_config")] = field(
        default_factory=dict
    )
    """TapConfig overrides for a fresh model, as JSON on the command line: '{"d_model": 96}'"""
    control_hz: float = CONTROL_HZ  # episodes must be at this control rate
    until_r2: float | None = None
    """Stage 1: stop at the first evaluation (every eval_every steps) where the validation R² of
    dx, dy and dz each reaches this (a dimension without variance is left out); `steps` stays
    the bound. The sidecar's provenance says which one stopped the run and the R² reached. The
    R² is judged on val_samples fixed transitions: raise it for a steadier rule (docs/experiment.md)"""

    def __post_init__(self) -> None:
        if self.stage not in [s.value for s in STAGES]:
            allowed = ", ".join(s.value for s in STAGES)
            raise ConfigError(f"stage must be one of {allowed}, got {self.stage!r}")
        self.stage = Stage(self.stage)
        if not self.data:
            raise ConfigError("data: give at least one dataset folder")
        for name in ("steps", "batch_size", "eval_every", "val_samples"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ConfigError(f"lr must be a positive number, got {self.lr}")
        if not 0 <= self.warmup_ratio < 1:
            raise ConfigError(f"warmup_ratio must be in [0, 1), got {self.warmup_ratio}")
        if not 0 <= self.val_fraction < 1:
            raise ConfigError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.freeze_encoder and self.stage != Stage.INVERSE_DYNAMICS:
            raise ConfigError("freeze_encoder is a Stage 1 (inverse_dynamics) option")
        self.reinit = tuple(self.reinit)
        if self.reinit and not self.init_from:
            raise ConfigError("reinit re-initialises modules of init_from: give init_from")
        unknown = sorted(set(self.reinit) - set(POLICY_MODULES))
        if unknown:
            raise ConfigError(f"reinit: unknown module(s) {unknown}; the modules are "
                              f"{', '.join(POLICY_MODULES)}")
        if self.until_r2 is not None:
            if self.stage != Stage.INVERSE_DYNAMICS:
                raise ConfigError("until_r2 is a Stage 1 (inverse_dynamics) option")
            if not (math.isfinite(self.until_r2) and 0 < self.until_r2 < 1):
                raise ConfigError(f"until_r2 must be in (0, 1), got {self.until_r2}")
            if self.val_fraction <= 0:
                raise ConfigError("until_r2 is checked on the validation split: set "
                                  "val_fraction > 0")
        self.betas = tuple(self.betas)
        self.data = [str(d) for d in self.data]


# ----------------------------------------------------------------------------- data
def build_datasets(cfg: TrainConfig, image_size: int):
    """(train, val or None, full) datasets of the stage; full carries the skip report. All
    three read the episodes at cfg.control_hz, so the validation loss measures the task the
    policy trains on."""
    kind = InverseDynamicsDataset if cfg.stage == Stage.INVERSE_DYNAMICS else BehaviorCloningDataset
    full = kind(cfg.data, image_size=image_size, control_hz=cfg.control_hz)
    train_eps, val_eps = split_episodes(full.episodes, cfg.val_fraction, cfg.seed)
    train = kind(cfg.data, image_size=image_size, control_hz=cfg.control_hz, episodes=train_eps)
    val = (kind(cfg.data, image_size=image_size, control_hz=cfg.control_hz, episodes=val_eps)
           if val_eps else None)
    return train, val, full



# ----------------------------------------------------------------------------- model
def build_policy(cfg: TrainConfig, train_ds) -> TapPolicy:
    """A fresh policy (or one from init_from) with this stage's action statistics.

    Stage 2 keeps every Stage 1 weight but normalises actions with the bounds of its own
    demos: the head predicts the task's actions in [-1, 1], and play's action range (wider,
    and with a different gripper mix) would waste that range."""
    torch.manual_seed(cfg.seed)
    if cfg.init_from:
        policy = checkpoint.load(cfg.init_from)
        policy.train()
        if cfg.reinit:
            fresh = initial_policy(policy.cfg, cfg.seed)  # as this seed's BC starts
            for name in cfg.reinit:
                getattr(policy, name).load_state_dict(getattr(fresh, name).state_dict())
    else:
        policy = initial_policy(TapConfig(**cfg.model), cfg.seed)
    if cfg.stage == Stage.BEHAVIOR_CLONING:
        words = policy.vocab.words[2:] + [
            w for w in Vocabulary.build(train_ds.instructions(), 10**6).words[2:]
            if w not in policy.vocab.index
        ]
        policy.set_vocabulary(Vocabulary(words))
    low, high = action_bounds(torch.from_numpy(train_ds.actions()))
    policy.action_low.copy_(low)
    policy.action_high.copy_(high)
    policy.stage = cfg.stage
    if cfg.stage == Stage.INVERSE_DYNAMICS:
        policy.psi.requires_grad_(False)  # no instruction in Stage 1 (and DDP wants every
        # trainable parameter to receive a gradient)
    if cfg.freeze_encoder:
        policy.phi.requires_grad_(False)
    return policy


def lr_at(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up over warmup_ratio of the steps, then cosine decay to 0."""
    warm = max(1, int(cfg.warmup_ratio * cfg.steps))
    if step < warm:
        return cfg.lr * (step + 1) / warm
    progress = (step - warm) / max(1, cfg.steps - warm)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def _forward(policy, obs, goal, stage: Stage) -> torch.Tensor:
    """Normalised actions predicted for a batch."""
    if stage == Stage.INVERSE_DYNAMICS:
        return policy(obs, next_obs=goal)
    base = getattr(policy, "module", policy)  # unwrap DDP
    return policy(obs, instruction_ids=base.encode_instruction(goal))


def compute_loss(policy, obs, goal, actions, stage: Stage) -> torch.Tensor:
    """MSE in normalised action space."""
    base = getattr(policy, "module", policy)  # unwrap DDP
    pred = _forward(policy, obs, goal, stage)
    return torch.nn.functional.mse_loss(pred, base.normalize(actions))


# ----------------------------------------------------------------------------- loop
TRANSLATION = ("dx", "dy", "dz")  # the action dimensions until_r2 judges (a_t[:3])


@torch.no_grad()
def validate(policy, val_ds, cfg: TrainConfig, r2: bool = False
             ) -> tuple[float | None, dict[str, float] | None]:
    """(validation loss, and with `r2` the R² of dx, dy, dz in env units: NaN for a dimension
    without variance) on the fixed validation transitions, from one forward pass each."""
    if val_ds is None:
        return None, None
    policy.eval()
    idx = rng(cfg.seed, 999).permutation(len(val_ds))[: cfg.val_samples]
    total = 0.0
    preds, targets = [], []
    for start in range(0, len(idx), cfg.batch_size):
        chunk = idx[start : start + cfg.batch_size]
        obs, goal, actions = get_batch(val_ds, chunk, cfg.stage)
        pred = _forward(policy, obs, goal, cfg.stage)
        total += torch.nn.functional.mse_loss(pred, policy.normalize(actions)).item() * len(chunk)
        if r2:
            preds.append(policy.denormalize(pred)[:, :3].double().numpy())
            targets.append(actions[:, :3].double().numpy())
    policy.train()
    if not r2:
        return total / len(idx), None
    scores = r2_scores(np.concatenate(targets), np.concatenate(preds))
    return total / len(idx), dict(zip(TRANSLATION, map(float, scores), strict=True))


NEGLIGIBLE_STD = 1e-4  # env units (0.1 mm, 0.006 deg): a target spread below this has no R²


def r2_scores(y: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """R² of each column of y (N, K); NaN for a column whose spread is negligible (play never
    tilts the gripper: its roll / pitch actions vary by 1e-8 rad, and an R² there would only
    measure float noise)."""
    y, pred = np.asarray(y, dtype=np.float64), np.asarray(pred, dtype=np.float64)
    ss = ((y - y.mean(0)) ** 2).sum(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        r2 = 1 - ((y - pred) ** 2).sum(0) / ss
    return np.where(y.std(0) > NEGLIGIBLE_STD, r2, np.nan)


def r2_reached(scores: dict[str, float] | None, target: float) -> bool:
    """Every dimension with an R² (not NaN) reaches `target`, and at least one has one."""
    finite = [v for v in (scores or {}).values() if math.isfinite(v)]
    return bool(finite) and min(finite) >= target


@dataclass
class Session:
    """What one training run holds while it steps (see `setup`)."""

    cfg: TrainConfig
    accel: Any  # accelerate.Accelerator
    policy: TapPolicy  # unwrapped: what checkpoints save
    model: Any  # the policy as accel.prepare wrapped it (DDP across processes)
    optimizer: torch.optim.Optimizer
    params: list[torch.nn.Parameter]  # the trainable ones
    train_ds: InverseDynamicsDataset | BehaviorCloningDataset
    val_ds: InverseDynamicsDataset | BehaviorCloningDataset | None
    provenance: dict
    start: int  # first step to run (after a resume)


def setup(cfg: TrainConfig) -> Session:
    """Datasets, policy, optimiser and (with cfg.resume) the state of an interrupted run."""
    from accelerate import Accelerator  # heavy: only training pays for it

    keep_freed_memory()  # the step's tensors from memory already mapped (tap_core/allocator)
    accel = Accelerator(cpu=not torch.cuda.is_available(),
                        mixed_precision="bf16" if cfg.bf16 else "no")
    out = Path(cfg.out)
    image_size = TapConfig(**cfg.model).image_size if not cfg.init_from else \
        checkpoint.read_sidecar(cfg.init_from)["config"]["image_size"]
    train_ds, val_ds, full = build_datasets(cfg, image_size)
    if accel.is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        print(f"[train] {cfg.stage}: {full.describe()}", flush=True)
    policy = build_policy(cfg, train_ds)
    params = [p for p in policy.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, cfg)
    start = load_resume(out, policy, optimizer) if cfg.resume else 0
    model, optimizer = accel.prepare(policy, optimizer)
    provenance = _provenance(cfg, full, train_ds, val_ds, accel.num_processes, accel.device.type)
    session = Session(cfg, accel, policy, model, optimizer, params, train_ds, val_ds,
                      provenance, start)
    if start and accel.is_main_process:
        metrics_until(out, start)
        if not all(f.is_file() for f in checkpoint.paths(out / f"step-{start:08d}")):
            save_step_checkpoint(session, start)
    return session


def make_optimizer(params: list[torch.nn.Parameter], cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW, fused where this torch build supports it (one kernel for all parameters: faster
    than the foreach one, same update rule)."""
    kwargs = dict(lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    try:
        return torch.optim.AdamW(params, fused=True, **kwargs)
    except (RuntimeError, ValueError) as err:
        print(f"[train] fused AdamW unavailable ({err}); using the foreach one", flush=True)
        return torch.optim.AdamW(params, **kwargs)


PREFETCH_DEPTH = 2  # batches prepared ahead with cfg.prefetch (a Stage 1 batch of 64: 25 MB)


def step_batch(s: Session, step: int):
    """(obs, goal, actions) of `step` on this process (indices, frames, augmentation)."""
    cfg = s.cfg
    return train_batch(s.train_ds, cfg.stage, cfg.seed, step, s.accel.process_index,
                       cfg.batch_size, cfg.augment)


def step_batches(s: Session, steps: range, prefetch: bool | None = None) -> Prefetcher:
    """The batches of `steps` in order; prepared ahead on a background thread with `prefetch`
    (when None: `prefetches(s.cfg)`). Use it as a context manager (it joins the thread)."""
    ahead = prefetches(s.cfg) if prefetch is None else prefetch
    return Prefetcher(lambda step: step_batch(s, step), steps, PREFETCH_DEPTH if ahead else 0)


def prefetches(cfg: TrainConfig) -> bool:
    """Whether training prepares its batches ahead: cfg.prefetch, where a core is left for the
    thread. With as many torch threads as cores it would take one of OpenMP's, and each of the
    step's parallel regions waits at its barrier for the preempted thread: slower than no
    prefetching (measured: docs/benchmarks.md, "Page faults, the prefetch rule")."""
    return cfg.prefetch and torch.get_num_threads() < available_cores()


def train_step(s: Session, step: int, batch=None) -> float:
    """One optimiser step on step's batch (`batch`, from `step_batches`, or prepared now: its
    indices, augmentation and dropout draws all derive from (seed, step, rank)); returns the
    loss."""
    cfg, accel = s.cfg, s.accel
    for group in s.optimizer.param_groups:
        group["lr"] = lr_at(cfg, step)
    obs, goal, actions = step_batch(s, step) if batch is None else batch
    torch.manual_seed(torch_step_seed(cfg.seed, step))  # dropout
    with accel.autocast():
        loss = compute_loss(s.model, obs, goal, actions, cfg.stage)
    s.optimizer.zero_grad(set_to_none=True)
    accel.backward(loss)
    accel.clip_grad_norm_(s.params, cfg.grad_clip)
    s.optimizer.step()
    return loss.item()


def run_training(cfg: TrainConfig, progress: bool = True) -> tuple[TapPolicy, Path]:
    """Train; returns the (unwrapped) policy and the final checkpoint path."""
    t_start = time.time()
    s = setup(cfg)
    accel = s.accel
    bar = tqdm(range(s.start, cfg.steps), initial=s.start, total=cfg.steps, desc=str(cfg.stage),
               disable=not (progress and accel.is_main_process), dynamic_ncols=True)
    window, t_window = [], time.perf_counter()
    done, scores, stopped_by = min(s.start, cfg.steps), None, "steps"
    s.model.train()
    with step_batches(s, range(s.start, cfg.steps)) as batches:
        for step, batch in zip(bar, batches, strict=True):
            window.append(train_step(s, step, batch))
            bar.set_postfix(loss=f"{window[-1]:.4f}")
            done = step + 1
            if done % cfg.eval_every == 0 or done == cfg.steps:
                rate = len(window) * cfg.batch_size * accel.num_processes / (
                    time.perf_counter() - t_window)
                scores = _log_and_save(s, done, window, rate)
                window, t_window = [], time.perf_counter()
                if cfg.until_r2 is not None and r2_reached(scores, cfg.until_r2):
                    stopped_by = "until_r2"
                    break
    bar.close()
    s.provenance["wall_time_s"] = round(time.time() - t_start, 1)
    if cfg.until_r2 is not None:  # what ended the run, and the R² it reached
        s.provenance["stopped_by"] = stopped_by
        s.provenance["val_r2"] = _json_r2(scores)
    final = Path(cfg.out) / "final"
    if accel.is_main_process:
        checkpoint.save(s.policy, final, {**s.provenance, "step": done})
    accel.wait_for_everyone()
    return s.policy, checkpoint.paths(final)[0]


def _json_r2(scores: dict[str, float] | None) -> dict[str, float | None] | None:
    """R² scores for JSON: rounded, NaN as null."""
    if scores is None:
        return None
    return {k: round(v, 4) if math.isfinite(v) else None for k, v in scores.items()}


def _log_and_save(s: Session, step: int, window: list[float], rate: float
                  ) -> dict[str, float] | None:
    """Append a metrics line (train and validation loss, lr, samples/s; with until_r2 the
    validation R² of dx, dy, dz); save the resume state and a checkpoint. Returns that R²
    (None without until_r2), on every process."""
    cfg, policy = s.cfg, s.policy
    val, scores = validate(policy, s.val_ds, cfg, r2=cfg.until_r2 is not None)
    if not s.accel.is_main_process:
        return scores
    out = Path(cfg.out)
    line = {"step": step, "loss": float(np.mean(window)), "val_loss": val,
            "lr": lr_at(cfg, step - 1), "samples_per_s": round(rate, 1)}
    if scores is not None:
        line["val_r2"] = _json_r2(scores)
    with open(out / "metrics.jsonl", "a") as f:
        f.write(json.dumps(line) + "\n")
    save_resume(out, policy, s.optimizer, step, window)
    save_step_checkpoint(s, step)
    return scores


def save_step_checkpoint(s: Session, step: int) -> None:
    """The checkpoint of `step`. Written after the resume state of `step`, and again by a
    resume that finds it missing (a run stopped between the two): so the latest step
    checkpoint is always the step a resume continues from."""
    checkpoint.save(s.policy, Path(s.cfg.out) / f"step-{step:08d}",
                    {**s.provenance, "step": step})


def _provenance(cfg, full, train_ds, val_ds, world_size: int, device: str) -> dict:
    return {
        "command": " ".join(["tap", *sys.argv[1:]]) if sys.argv else "",
        "train_config": dataclasses.asdict(cfg),
        "data": {
            "roots": cfg.data,
            "episodes": len(full.episodes),
            "transitions": len(full),
            "train_transitions": len(train_ds),
            "val_transitions": len(val_ds) if val_ds else 0,
            "skipped": dict(full.skipped.reasons),
            "instructions": full.instructions(),
        },
        "world_size": world_size,
        "device": device,
        "torch": torch.__version__,
    }


def train(cfg: TrainConfig, progress: bool = True) -> Path:
    """Train and return the final checkpoint path."""
    return run_training(cfg, progress)[1]
