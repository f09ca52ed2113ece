"""Where a TAP policy looks: Grad-CAM of phi's spatial layer, measured against the scene's
segmentation.

`gradcam` attributes one scalar of the predicted action (its magnitude along its own
direction by default) to a spatial layer of phi through captum's `LayerGradCam` and returns
raw, non-negative maps upsampled to the frame; normalising them is a display choice
(`normalise_maps`). With `next_obs` (Stage 1) phi encodes o_t and o_{t+1} in one batched call,
so the layer output is (2B, C, h, w): only the o_t half is kept. Guided Grad-CAM, Integrated
Gradients and Occlusion are there for comparison, SmoothGrad-style noise averaging as an
option.

`region_mass` turns a map into the share of attention per segmentation category, the pointing
game asks whether the peak lies on the gripper or the target, `summarize_masses` aggregates
many frames with bootstrap 95% intervals beside each category's chance level (its pixel share),
and two sanity checks from Adebayo et al. (2018) test the maps themselves: model-parameter
randomisation and a deletion curve against random pixels.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from captum.attr import (
    GuidedBackprop,
    IntegratedGradients,
    LayerAttribution,
    LayerGradCam,
    Occlusion,
)
from scipy.stats import spearmanr
from torch import nn

from tap_core.data.episode import Episode
from tap_core.errors import AnalysisError
from tap_core.model import ACTION_DIM, TapConfig, TapPolicy, frames_to_tensor

try:  # the sim owns the category ids; keep the same order if it is not importable yet
    from tap_core.sim import CATEGORIES
except (ImportError, AttributeError):
    CATEGORIES = ("background", "table", "arm", "gripper", "target", "other", "distractor")

TARGETS = ("action_direction", "translation_norm", "gripper")  # plus "dim:k" / "-dim:k"
METHODS = ("gradcam", "guided_gradcam", "integrated_gradients", "occlusion")
METHOD_LABELS = {
    "gradcam": "Grad-CAM",
    "guided_gradcam": "Guided Grad-CAM",
    "integrated_gradients": "Integrated Gradients",
    "occlusion": "Occlusion",
}
NORMALISATIONS = ("per_map", "shared")
ACTION_SPACES = ("normalised", "env")
GOALS = ("next_obs", "instruction")
POINTING_HITS = ("gripper", "target")
_EPS = 1e-12


# ----------------------------------------------------------------------------- config
@dataclass
class AttentionConfig:
    """How a map is computed (one config for every method)."""

    target: str = "action_direction"  # scalar of the action to explain: see TARGETS, "dim:k"
    method: str = "gradcam"  # one of METHODS
    layer: str = "feature_layer"  # module path inside policy.phi (see spatial_layers)
    action_space: str = "normalised"  # explain the normalised action or the env-unit action
    smoothgrad_samples: int = 0  # > 0: average the map over this many noisy copies of o_t
    smoothgrad_sigma: float = 0.1  # std of the SmoothGrad noise, in [0, 1] pixel units
    ig_steps: int = 24  # Integrated Gradients: path steps (baseline: a black frame)
    occlusion_window: int = 16  # Occlusion: side of the square patch, pixels
    occlusion_stride: int = 8  # Occlusion: stride of the patch, pixels
    batch_size: int = 64  # frames per attribution call
    seed: int = 0  # seeds the SmoothGrad noise

    def __post_init__(self) -> None:
        target_dim(self.target)  # validates
        if self.method not in METHODS:
            raise AnalysisError(f"unknown method {self.method!r}; allowed: {', '.join(METHODS)}")
        if self.action_space not in ACTION_SPACES:
            raise AnalysisError(f"action_space {self.action_space!r} is not one of "
                                f"{', '.join(ACTION_SPACES)}")
        for name in ("ig_steps", "occlusion_window", "occlusion_stride", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise AnalysisError(f"AttentionConfig.{name} must be >= 1, got "
                                    f"{getattr(self, name)}")
        if self.smoothgrad_samples < 0:
            raise AnalysisError(f"smoothgrad_samples must be >= 0, got {self.smoothgrad_samples}")
        if not 0.0 <= self.smoothgrad_sigma <= 1.0:
            raise AnalysisError(f"smoothgrad_sigma must be in [0, 1], got {self.smoothgrad_sigma}")


def target_dim(target: str) -> tuple[str, int | None, float]:
    """Parse a target name into (kind, action dimension, sign); raise on anything else."""
    if target in TARGETS:
        return target, None, 1.0
    sign, body = (-1.0, target[1:]) if target.startswith("-") else (1.0, target)
    if body.startswith("dim:"):
        try:
            dim = int(body[4:])
        except ValueError:
            dim = -1
        if 0 <= dim < ACTION_DIM:
            return "dim", dim, sign
    raise AnalysisError(
        f"unknown target {target!r}; allowed: {', '.join(TARGETS)}, 'dim:k' or '-dim:k' with "
        f"k in 0..{ACTION_DIM - 1} (a signed action dimension)"
    )


# ----------------------------------------------------------------------------- the scalar
class ActionScalar(nn.Module):
    """The policy followed by one scalar per example: what the attribution explains."""

    def __init__(self, policy: TapPolicy, target: str, action_space: str = "normalised"):
        super().__init__()
        self.policy = policy
        self.kind, self.dim, self.sign = target_dim(target)
        self.env_units = action_space == "env"

    def forward(
        self,
        obs: torch.Tensor,
        next_obs: torch.Tensor | None = None,
        instruction_ids: torch.Tensor | None = None,
    ) -> torch.Tensor:
        a = self.policy(obs, next_obs, instruction_ids)  # (B, 7) normalised
        if self.env_units:  # the de-normalisation without its clamp, so gradients survive
            span = self.policy.action_high - self.policy.action_low
            a = (a + 1.0) / 2.0 * span + self.policy.action_low
        if self.kind == "action_direction":
            direction = a.detach() / a.detach().norm(dim=1, keepdim=True).clamp_min(_EPS)
            return (a * direction).sum(dim=1)  # (B,)
        if self.kind == "translation_norm":
            return (a[:, :3].pow(2).sum(dim=1) + _EPS).sqrt()
        if self.kind == "gripper":
            return a[:, ACTION_DIM - 1]
        return self.sign * a[:, self.dim]


# ----------------------------------------------------------------------------- inputs
def spatial_layers(policy: TapPolicy) -> list[str]:
    """Module paths inside policy.phi whose output is a (B, C, h, w) map (Grad-CAM layers)."""
    names = [f"stem.{i}" for i in range(len(policy.phi.stem))]
    return names + ["feature_layer", "feature_act", "pool"]


def resolve_layer(policy: TapPolicy, layer: str) -> nn.Module:
    """The phi module named `layer` (optionally prefixed 'phi.'); AnalysisError if not spatial."""
    name = layer.removeprefix("phi.")
    allowed = spatial_layers(policy)
    if name not in allowed:
        raise AnalysisError(f"unknown layer {layer!r}; allowed spatial layers of phi: "
                            f"{', '.join(allowed)}")
    return policy.phi.get_submodule(name)


def goal_kind(policy: TapPolicy) -> str:
    """'next_obs' for a Stage 1 (inverse dynamics) policy, 'instruction' for a BC policy."""
    if policy.stage == "inverse_dynamics":
        return "next_obs"
    if policy.stage == "behavior_cloning":
        return "instruction"
    raise AnalysisError(f"policy stage {policy.stage!r} does not say which goal it reads; pass "
                        f"kind='next_obs' or kind='instruction'")


def as_obs(frames, cfg: TapConfig, name: str = "obs") -> torch.Tensor:
    """Frames (B, H, W, 3) uint8 or float tensors (B, 3, H, W) in [0, 1] -> float tensor."""
    if isinstance(frames, np.ndarray) and frames.dtype == np.uint8:
        frames = frames_to_tensor(np.ascontiguousarray(frames))
    x = torch.as_tensor(frames)
    if x.ndim == 3:
        x = x[None]
    size = cfg.image_size
    if x.ndim != 4 or tuple(x.shape[1:]) != (3, size, size):
        raise AnalysisError(f"{name} has shape {list(x.shape)} but the checkpoint expects "
                            f"[B, 3, {size}, {size}] frames (image_size {size}): a checkpoint "
                            "of another config?")
    if not torch.is_floating_point(x):
        raise AnalysisError(f"{name} must be uint8 (B, H, W, 3) or float in [0, 1], got {x.dtype}")
    return x.float()


def _goal_inputs(
    policy: TapPolicy, obs: torch.Tensor, next_obs, instruction
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    if (next_obs is None) == (instruction is None):
        raise AnalysisError("give exactly one of next_obs (Stage 1) or instruction (Stage 2)")
    if next_obs is not None:
        nxt = as_obs(next_obs, policy.cfg, "next_obs")
        if nxt.shape != obs.shape:
            raise AnalysisError(f"next_obs {list(nxt.shape)} != obs {list(obs.shape)}")
        return nxt.to(obs.device), None
    texts = [instruction] * obs.shape[0] if isinstance(instruction, str) else list(instruction)
    if len(texts) != obs.shape[0]:
        raise AnalysisError(f"{len(texts)} instructions for {obs.shape[0]} frames")
    if any(not t or not t.strip() for t in texts):
        raise AnalysisError("empty instruction: a Stage 2 / BC policy needs the instruction text")
    return None, policy.encode_instruction(texts)


# ----------------------------------------------------------------------------- maps
def gradcam(
    policy: TapPolicy,
    obs,
    *,
    next_obs=None,
    instruction: str | Sequence[str] | None = None,
    target: str = "action_direction",
    config: AttentionConfig | None = None,
) -> np.ndarray:
    """Attention maps (B, H, W) float32: raw, non-negative, frame-shaped, not normalised.

    Exactly one of `next_obs` (Stage 1) or `instruction` (Stage 2 / BC) is given. The method,
    layer and SmoothGrad option come from `config` (default: Grad-CAM at phi.feature_layer);
    `target` overrides config.target when config is not given."""
    cfg = config or AttentionConfig(target=target)
    layer = resolve_layer(policy, cfg.layer)
    x = as_obs(obs, policy.cfg).to(policy.action_low.device)
    nxt, ids = _goal_inputs(policy, x, next_obs, instruction)
    model = ActionScalar(policy, cfg.target, cfg.action_space)
    was_training = policy.training
    policy.eval()
    try:
        chunks = []
        for s in range(0, x.shape[0], cfg.batch_size):
            sl = slice(s, s + cfg.batch_size)
            chunks.append(_attribute(model, layer, x[sl], _cut(nxt, sl), _cut(ids, sl), cfg))
    finally:
        policy.train(was_training)
    return np.concatenate(chunks).astype(np.float32)


def _cut(t: torch.Tensor | None, sl: slice) -> torch.Tensor | None:
    return None if t is None else t[sl]


def _attribute(model, layer, obs, nxt, ids, cfg: AttentionConfig) -> np.ndarray:
    """One chunk, optionally averaged over SmoothGrad noise (noise on o_t only)."""
    n = cfg.smoothgrad_samples
    if n == 0:
        return _method(model, layer, obs, nxt, ids, cfg).numpy()
    gen = torch.Generator().manual_seed(cfg.seed)
    b = obs.shape[0]
    noise = torch.randn((n, *obs.shape), generator=gen) * cfg.smoothgrad_sigma
    noisy = (obs[None] + noise.to(obs.device)).clamp(0.0, 1.0).flatten(0, 1)  # (n*B, 3, H, W)
    maps = _method(model, layer, noisy, _repeat(nxt, n), _repeat(ids, n), cfg)  # (n*B, H, W)
    return maps.view(n, b, *maps.shape[1:]).mean(0).numpy()


def _repeat(t: torch.Tensor | None, n: int) -> torch.Tensor | None:
    return None if t is None else t.repeat(n, *([1] * (t.ndim - 1)))  # (n*B, ...)


def _method(model, layer, obs, nxt, ids, cfg: AttentionConfig) -> torch.Tensor:
    """(B, H, W) non-negative maps of one method, detached on the CPU."""
    args = (nxt, ids)
    size = obs.shape[-2:]
    if cfg.method in ("gradcam", "guided_gradcam"):
        cam = _layer_gradcam(model, layer, obs, args)  # (B, 1, h, w)
        cam = LayerAttribution.interpolate(cam, tuple(size), interpolate_mode="bilinear")
        if cfg.method == "gradcam":
            return cam[:, 0].clamp_min(0.0).detach().cpu()
        # Guided backprop rectifies gradients at nn.ReLU modules only; TapPolicy uses GELU, so
        # here it is the plain input gradient times the upsampled Grad-CAM map
        with warnings.catch_warnings():  # captum notes it hooks ReLUs / sets requires_grad
            warnings.simplefilter("ignore", UserWarning)
            guided = GuidedBackprop(model).attribute(obs, additional_forward_args=args)
        return (guided * cam).abs().sum(1).detach().cpu()
    if cfg.method == "integrated_gradients":
        attr = IntegratedGradients(model).attribute(
            obs, baselines=torch.zeros_like(obs), additional_forward_args=args,
            n_steps=cfg.ig_steps, internal_batch_size=max(cfg.batch_size, obs.shape[0]),
        )
        return attr.abs().sum(1).detach().cpu()
    w, s = cfg.occlusion_window, cfg.occlusion_stride
    attr = Occlusion(model).attribute(
        obs, sliding_window_shapes=(3, w, w), strides=(3, s, s), baselines=0.5,
        additional_forward_args=args, perturbations_per_eval=16,
    )
    return attr.mean(1).clamp_min(0.0).detach().cpu()


def _layer_gradcam(model, layer, obs: torch.Tensor, args) -> torch.Tensor:
    cam = LayerGradCam(model, layer).attribute(
        obs, additional_forward_args=args, relu_attributions=True
    )
    b = obs.shape[0]
    if cam.shape[0] == 2 * b:  # Stage 1: phi ran once on [o_t ; o_{t+1}]; keep the o_t half
        cam = cam[:b]
    if cam.ndim != 4 or cam.shape[0] != b:
        raise AnalysisError(f"layer output of shape {list(cam.shape)} is not a (B, C, h, w) map")
    return cam


def normalise_maps(maps: Sequence[np.ndarray], mode: str = "per_map") -> list[np.ndarray]:
    """Display scaling to [0, 1]: each map by its own max, or all by one shared max.

    Per-map scaling hides magnitude differences between checkpoints; 'shared' keeps them."""
    if mode not in NORMALISATIONS:
        raise AnalysisError(f"normalisation {mode!r} is not one of {', '.join(NORMALISATIONS)}")
    maps = [np.asarray(m, dtype=np.float32) for m in maps]
    if mode == "shared":
        top = max((float(m.max()) for m in maps if m.size), default=0.0)
        return [m / top if top > 0 else np.zeros_like(m) for m in maps]
    return [m / float(m.max()) if m.size and m.max() > 0 else np.zeros_like(m) for m in maps]


# ----------------------------------------------------------------------------- episodes
def frame_inputs(episode: Episode, frames: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """(o_t, o_{t+1}) uint8 arrays for the frame indices t (each in 0..T-1)."""
    t_max = episode.num_steps - 1
    idx = [int(f) for f in frames]
    bad = [f for f in idx if not 0 <= f <= t_max]
    if bad:
        raise AnalysisError(f"frame index {bad[0]} out of range: this episode has "
                            f"{episode.num_steps} steps, so frames 0..{t_max} have a next frame")
    arr = np.asarray(episode.frames)
    return arr[idx], arr[[f + 1 for f in idx]]


def attend(
    policy: TapPolicy,
    episode: Episode,
    frames: Sequence[int],
    *,
    instruction: str | None = None,
    kind: str | None = None,
    config: AttentionConfig | None = None,
) -> np.ndarray:
    """Maps (B, H, W) of an episode's frames with the goal the policy's stage reads.

    Stage 1 gets o_{t+1} from the episode; Stage 2 / BC get `instruction`, by default the
    episode's own."""
    kind = kind or goal_kind(policy)
    if kind not in GOALS:
        raise AnalysisError(f"kind {kind!r} is not one of {', '.join(GOALS)}")
    obs, nxt = frame_inputs(episode, frames)
    if kind == "next_obs":
        return gradcam(policy, obs, next_obs=nxt, config=config)
    text = episode.instruction if instruction is None else instruction
    return gradcam(policy, obs, instruction=text, config=config)


# ----------------------------------------------------------------------------- region mass
def _check_seg(cams: np.ndarray, segs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cams, segs = np.asarray(cams, dtype=np.float64), np.asarray(segs)
    if cams.ndim == 2:
        cams, segs = cams[None], segs[None] if segs.ndim == 2 else segs
    if cams.shape != segs.shape:
        raise AnalysisError(f"attention map {cams.shape} and segmentation {segs.shape} differ "
                            "in shape")
    if segs.size and (segs.min() < 0 or segs.max() >= len(CATEGORIES)):
        raise AnalysisError(f"segmentation ids must be in 0..{len(CATEGORIES) - 1} "
                            f"({', '.join(CATEGORIES)}), got {int(segs.min())}..{int(segs.max())}")
    return cams, segs.astype(np.int64)


def region_masses(cams: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """(B, K) share of positive attention per category (rows sum to 1; NaN for an empty map)."""
    cams, segs = _check_seg(cams, segs)
    pos = np.clip(cams, 0.0, None).reshape(len(cams), -1)
    ids = segs.reshape(len(segs), -1)
    k = len(CATEGORIES)
    out = np.stack([np.bincount(i, weights=w, minlength=k) for i, w in zip(ids, pos, strict=True)])
    total = out.sum(1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, out / total, np.nan)


def region_mass(cam: np.ndarray, seg: np.ndarray) -> dict[str, float]:
    """Share of positive attention per category {name: share}, summing to 1.

    A batch (B, H, W) gives the mean of the per-frame shares (each frame weighs the same)."""
    rows = region_masses(cam, seg)
    valid = rows[~np.isnan(rows).any(1)]
    if not len(valid):
        raise AnalysisError("the attention map has no positive mass, so it has no region shares")
    return dict(zip(CATEGORIES, valid.mean(0).tolist(), strict=True))


def chance_levels(segs: np.ndarray) -> dict[str, float]:
    """Each category's mean share of pixels: the region mass of a uniform map."""
    segs = np.asarray(segs)
    return region_mass(np.ones(segs.shape, dtype=np.float32), segs)


def peak_categories(cams: np.ndarray, segs: np.ndarray, tolerance: int = 0) -> list[set[int]]:
    """Categories within `tolerance` pixels (Chebyshev) of each map's peak."""
    cams, segs = _check_seg(cams, segs)
    out = []
    for cam, seg in zip(cams, segs, strict=True):
        r, c = np.unravel_index(int(np.argmax(cam)), cam.shape)
        win = seg[max(r - tolerance, 0): r + tolerance + 1, max(c - tolerance, 0): c + tolerance + 1]
        out.append(set(np.unique(win).tolist()))
    return out


def pointing_game(
    cams: np.ndarray, segs: np.ndarray, hits: Sequence[str] = POINTING_HITS, tolerance: int = 0
) -> dict[str, float]:
    """Share of maps whose peak lies on each category in `hits` and on any of them."""
    unknown = [h for h in hits if h not in CATEGORIES]
    if unknown:
        raise AnalysisError(f"unknown category {unknown[0]!r}; allowed: {', '.join(CATEGORIES)}")
    peaks = peak_categories(cams, segs, tolerance)
    ids = {h: CATEGORIES.index(h) for h in hits}
    out = {f"peak_on_{h}": float(np.mean([i in p for p in peaks])) for h, i in ids.items()}
    out["hit_rate"] = float(np.mean([bool(p & set(ids.values())) for p in peaks]))
    return out


# ----------------------------------------------------------------------------- aggregation
def bootstrap_mean(
    values: np.ndarray, groups: np.ndarray | None = None, n_boot: int = 1000,
    level: float = 0.95, seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column means of `values` (N, K) and percentile bootstrap intervals.

    With `groups` (one label per row, e.g. the episode) whole groups are resampled, since
    frames of one episode are not independent."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or not len(values):
        raise AnalysisError(f"bootstrap needs a non-empty (N, K) array, got {values.shape}")
    rng = np.random.default_rng(seed)
    labels = np.arange(len(values)) if groups is None else np.asarray(groups)
    uniq, inv = np.unique(labels, return_inverse=True)
    sums = np.zeros((len(uniq), values.shape[1]))
    np.add.at(sums, inv, values)
    counts = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
    draws = rng.integers(0, len(uniq), size=(n_boot, len(uniq)))
    boot = sums[draws].sum(1) / counts[draws].sum(1)[:, None]  # (n_boot, K)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(boot, [alpha, 1.0 - alpha], axis=0)
    return values.mean(0), lo, hi


@dataclass
class FrameRecord:
    """Per-frame measurements of one model: region shares and the peak's categories."""

    model: str
    episode: str
    frame: int
    masses: np.ndarray  # (K,) shares, NaN when the map was empty
    peak: set[int] = field(default_factory=set)


def measure_episode(
    models: dict[str, TapPolicy],
    episode: Episode,
    name: str,
    *,
    frames: Sequence[int] | None = None,
    config: AttentionConfig | None = None,
    kinds: dict[str, str] | None = None,
) -> tuple[list[FrameRecord], np.ndarray]:
    """Region shares of every model on the episode's frames; also the frames' segmentations."""
    if episode.seg is None:
        raise AnalysisError(f"episode {name} has no segmentation; region masses need seg labels")
    idx = list(range(episode.num_steps)) if frames is None else [int(f) for f in frames]
    segs = np.asarray(episode.seg)[idx]
    records: list[FrameRecord] = []
    for model_name, policy in models.items():
        kind = (kinds or {}).get(model_name)
        cams = attend(policy, episode, idx, kind=kind, config=config)
        masses = region_masses(cams, segs)
        peaks = peak_categories(cams, segs)
        records += [FrameRecord(model_name, name, f, m, p)
                    for f, m, p in zip(idx, masses, peaks, strict=True)]
    return records, segs


def summarize_masses(
    records: Sequence[FrameRecord], segs: np.ndarray | Sequence[np.ndarray],
    n_boot: int = 1000, seed: int = 0,
) -> pd.DataFrame:
    """One row per (model, category): mean share, bootstrap 95% interval (episodes resampled),
    the category's chance level (pixel share), the peak-hit rate and the frame count."""
    segs = np.concatenate([np.asarray(s).reshape(-1, *np.asarray(s).shape[-2:]) for s in segs])
    chance = chance_levels(segs)
    rows = []
    for model in dict.fromkeys(r.model for r in records):
        mine = [r for r in records if r.model == model and not np.isnan(r.masses).any()]
        if not mine:
            continue
        values = np.stack([r.masses for r in mine])
        mean, lo, hi = bootstrap_mean(values, np.array([r.episode for r in mine]), n_boot,
                                      seed=seed)
        for k, cat in enumerate(CATEGORIES):
            rows.append({
                "model": model, "category": cat, "share": mean[k], "lo": lo[k], "hi": hi[k],
                "chance": chance[cat], "peak_rate": float(np.mean([k in r.peak for r in mine])),
                "frames": len(mine),
            })
    return pd.DataFrame(rows, columns=["model", "category", "share", "lo", "hi", "chance",
                                       "peak_rate", "frames"])


def pointing_summary(
    records: Sequence[FrameRecord], hits: Sequence[str] = POINTING_HITS, n_boot: int = 1000,
    seed: int = 0,
) -> pd.DataFrame:
    """Pointing game per model over many frames: share of peaks on each of `hits` and on any
    of them, with bootstrap 95% intervals (episodes resampled)."""
    ids = [CATEGORIES.index(h) for h in hits]
    rows = []
    for model in dict.fromkeys(r.model for r in records):
        mine = [r for r in records if r.model == model]
        values = np.array([[float(i in r.peak) for i in ids] + [float(bool(r.peak & set(ids)))]
                           for r in mine])
        mean, lo, hi = bootstrap_mean(values, np.array([r.episode for r in mine]), n_boot,
                                      seed=seed)
        for k, name in enumerate([*(f"peak on {h}" for h in hits), "peak on " + " or ".join(hits)]):
            rows.append({"model": model, "measure": name, "rate": mean[k], "lo": lo[k],
                         "hi": hi[k], "frames": len(mine)})
    return pd.DataFrame(rows, columns=["model", "measure", "rate", "lo", "hi", "frames"])


# ----------------------------------------------------------------------------- sanity checks
CASCADE = ("head", "f_theta", "psi", "phi")  # randomised top (output) first


def randomised_copy(policy: TapPolicy, parts: Sequence[str], seed: int = 0) -> TapPolicy:
    """A copy of the policy with the named parts re-initialised (global RNG left untouched)."""
    unknown = [p for p in parts if p not in CASCADE]
    if unknown:
        raise AnalysisError(f"unknown part {unknown[0]!r}; allowed: {', '.join(CASCADE)}")
    twin = copy.deepcopy(policy)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for part in parts:
            for m in getattr(twin, part).modules():
                reset = getattr(m, "reset_parameters", None) or getattr(m, "_reset_parameters", None)
                if reset is not None:
                    reset()
                    continue
                for param in m.parameters(recurse=False):  # bare parameters: pos, readout
                    nn.init.normal_(param, std=0.02)
    return twin.eval()


def _rank_corr(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.ravel(), b.ravel()
    if np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(spearmanr(a, b).statistic)


def parameter_randomisation(
    policy: TapPolicy, obs, *, next_obs=None, instruction=None,
    config: AttentionConfig | None = None, seed: int = 0,
) -> pd.DataFrame:
    """Cascading model-parameter randomisation (Adebayo et al., 2018): Spearman rank
    correlation between the trained policy's maps and maps after re-initialising the parts
    from the action head down to phi. Maps that depend on the weights fall towards 0."""
    base = gradcam(policy, obs, next_obs=next_obs, instruction=instruction, config=config)
    rows = []
    for depth in range(1, len(CASCADE) + 1):
        parts = CASCADE[:depth]
        twin = randomised_copy(policy, parts, seed)
        maps = gradcam(twin, obs, next_obs=next_obs, instruction=instruction, config=config)
        rhos = [_rank_corr(a, b) for a, b in zip(base, maps, strict=True)]
        rows.append({"randomised": " + ".join(parts), "rank_correlation": float(np.nanmean(rhos))
                     if not np.isnan(rhos).all() else float("nan"), "frames": len(rhos)})
    return pd.DataFrame(rows)


def deletion_curve(
    policy: TapPolicy, obs, cams: np.ndarray, *, next_obs=None, instruction=None,
    fractions: Sequence[float] = (0.0, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5),
    random_draws: int = 3, seed: int = 0,
) -> pd.DataFrame:
    """Faithfulness: blank the top-k% attended pixels of o_t (fill: the frame's mean colour)
    and measure the change of the normalised action, against as many random pixels."""
    x = as_obs(obs, policy.cfg)
    cams = np.asarray(cams)
    if cams.shape != (x.shape[0], *x.shape[-2:]):
        raise AnalysisError(f"maps {cams.shape} do not match frames {list(x.shape)}")
    nxt, ids = _goal_inputs(policy, x, next_obs, instruction)
    rng = np.random.default_rng(seed)
    n_pix = cams[0].size
    # rank pixels by attention; random keys break ties (flat regions) without a spatial bias
    order = np.stack([np.lexsort((rng.random(n_pix), -c.ravel())) for c in cams])
    with torch.no_grad():
        a0 = policy(x, nxt, ids)
        fill = x.mean(dim=(2, 3), keepdim=True).expand_as(x)
        rows = []
        for frac in fractions:
            k = int(round(float(frac) * n_pix))
            top = _action_change(policy, x, fill, order[:, :k], nxt, ids, a0)
            rand = np.mean([
                _action_change(policy, x, fill, np.stack([rng.permutation(n_pix)[:k]
                                                         for _ in cams]), nxt, ids, a0)
                for _ in range(random_draws)])
            rows.append({"fraction": float(frac), "attended": top, "random": float(rand)})
    return pd.DataFrame(rows)


def _action_change(policy, x, fill, pixels: np.ndarray, nxt, ids, a0) -> float:
    mask = torch.zeros(x.shape[0], x.shape[-2] * x.shape[-1], dtype=torch.bool)
    if pixels.size:
        mask.scatter_(1, torch.as_tensor(pixels, dtype=torch.long), True)
    mask = mask.view(x.shape[0], 1, *x.shape[-2:])
    blanked = torch.where(mask, fill, x)
    return float((policy(blanked, nxt, ids) - a0).norm(dim=1).mean())


# ----------------------------------------------------------------------------- workspace
ROLES = {  # role -> (sidecar stage, word in the file name, goal the role reads)
    "stage1": ("inverse_dynamics", "stage1", "next_obs"),
    "stage2": ("behavior_cloning", "stage2", "instruction"),
    "bc": ("behavior_cloning", "bc", "instruction"),
}


@dataclass
class CheckpointEntry:
    """A checkpoint found in the workspace: its weights path, path relative to the root, stage."""

    path: Path
    rel: str
    stage: str


def find_checkpoints(root: Path) -> list[CheckpointEntry]:
    """Every readable TAP checkpoint (safetensors + sidecar) under `root`, sorted by path."""
    from tap_core.checkpoint import read_sidecar
    from tap_core.errors import CheckpointError

    found = []
    for weights in sorted(Path(root).rglob("*.safetensors")):
        if weights.name.startswith("."):
            continue
        try:
            stage = read_sidecar(weights).get("stage", "untrained")
        except CheckpointError:
            continue
        found.append(CheckpointEntry(weights, str(weights.relative_to(root)), stage))
    return found


def default_checkpoints(root: Path, found: Sequence[CheckpointEntry] | None = None
                        ) -> dict[str, CheckpointEntry | None]:
    """The fixtures' Stage 1 / Stage 2 / BC checkpoints in the workspace's `checkpoints/` folder:
    sidecar stage and a name containing 'stage1', 'stage2' or 'bc' ('final' preferred)."""
    found = find_checkpoints(root) if found is None else found
    out: dict[str, CheckpointEntry | None] = {}
    for role, (stage, word, _) in ROLES.items():
        hits = [c for c in found if c.rel.startswith("checkpoints") and c.stage == stage
                and word in c.rel.lower()]
        hits.sort(key=lambda c: ("final" not in c.path.name, len(c.rel), c.rel))
        out[role] = hits[0] if hits else None
    return out


@contextlib.contextmanager
def torch_threads(n: int):
    """Run a block with `n` intra-op threads, then restore the previous setting. One thread
    suits single-frame attribution at 128x128 on a shared machine: little parallel work per
    op, and an oversubscribed thread pool can be ten times slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    try:
        yield
    finally:
        torch.set_num_threads(before)


# ----------------------------------------------------------------------------- bench
def _median_ms(fns: dict[str, object], rounds: int) -> dict[str, float]:
    """Median wall time (ms) of each function, measured in interleaved rounds so that a
    neighbour's load on a shared machine hits every candidate alike."""
    for fn in fns.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for key, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[key].append((time.perf_counter() - t0) * 1e3)
    return {k: float(np.median(v)) for k, v in times.items()}


def _forward_backward(policy: TapPolicy, obs, nxt, ids) -> None:
    policy.zero_grad(set_to_none=True)
    ActionScalar(policy, "action_direction")(obs, nxt, ids).sum().backward()


def bench(args: argparse.Namespace) -> dict[str, float]:
    """Grad-CAM cost per frame at the default config for both stages, against the model's own
    forward+backward on the same frames (overhead ratio), and pytorch-grad-cam if present."""
    quick = getattr(args, "quick", False)
    rounds, batch = (3, 8) if quick else (15, 16)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        stage1, stage2 = TapPolicy(TapConfig()).eval(), TapPolicy(TapConfig()).eval()
        size = stage1.cfg.image_size
        obs, nxt = torch.rand(batch, 3, size, size), torch.rand(batch, 3, size, size)
    text = ["put the carrot on the plate"] * batch
    ids = stage2.encode_instruction(text)
    fns = {
        "s1": lambda: gradcam(stage1, obs, next_obs=nxt),
        "s2": lambda: gradcam(stage2, obs, instruction=text),
        "fb1": lambda: _forward_backward(stage1, obs, nxt, None),
        "fb2": lambda: _forward_backward(stage2, obs, None, ids),
        "one": lambda: gradcam(stage2, obs[:1], instruction=text[:1]),
    }
    lib = _gradcam_lib(copy.deepcopy(stage2), ids)  # a copy: the library leaves hooks on it
    if lib is not None:
        fns["lib"] = lambda: lib(input_tensor=obs, targets=None)
    ms = _median_ms(fns, rounds)
    out = {
        "attention.stage1_ms_per_frame": ms["s1"] / batch,
        "attention.stage2_ms_per_frame": ms["s2"] / batch,
        "attention.both_stages_ms_per_frame": (ms["s1"] + ms["s2"]) / batch,
        "attention.model_fwd_bwd_ms_per_frame": (ms["fb1"] + ms["fb2"]) / 2.0 / batch,
        "attention.overhead_ratio": (ms["s1"] + ms["s2"]) / (ms["fb1"] + ms["fb2"]),
        "attention.stage2_single_frame_ms": ms["one"],
    }
    if lib is not None:
        out["attention.gradcam_lib_ms_per_frame"] = ms["lib"] / batch
        out["attention.stage2_vs_gradcam_lib"] = ms["s2"] / ms["lib"]
    return out


def _gradcam_lib(policy: TapPolicy, ids: torch.Tensor):
    """pytorch-grad-cam's GradCAM on the Stage 2 policy (same target and layer), or None."""
    cam_cls = _import_gradcam_lib()
    if cam_cls is None:
        return None

    class Wrapped(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.scalar = ActionScalar(policy, "action_direction")

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.scalar(x, None, ids[: x.shape[0]])[:, None]  # (B, 1)

    return cam_cls(model=Wrapped().eval(), target_layers=[policy.phi.feature_layer])


def _import_gradcam_lib():
    """pytorch_grad_cam.GradCAM. Its package imports torchvision at module level for helpers
    GradCAM does not use; without torchvision (it breaks beside the CPU torch wheel) those
    names are stubbed for the import only."""
    import importlib
    import sys
    import types

    try:
        importlib.import_module("torchvision")
        from pytorch_grad_cam import GradCAM
        return GradCAM
    except ImportError:
        pass
    stubs = {}
    for name in ("torchvision", "torchvision.transforms", "torchvision.transforms.functional"):
        stubs[name] = types.ModuleType(name)
    for attr in ("Compose", "Normalize", "ToTensor"):
        setattr(stubs["torchvision.transforms"], attr, object)
    stubs["torchvision.transforms.functional"].resize = None
    stubs["torchvision"].transforms = stubs["torchvision.transforms"]
    stubs["torchvision.transforms"].functional = stubs["torchvision.transforms.functional"]
    sys.modules.update(stubs)
    try:
        from pytorch_grad_cam import GradCAM
        return GradCAM
    except ImportError:
        return None
    finally:
        for name in stubs:
            sys.modules.pop(name, None)


__all__ = [
    "CATEGORIES", "TARGETS", "METHODS", "NORMALISATIONS", "AttentionConfig", "ActionScalar",
    "gradcam", "attend", "normalise_maps", "spatial_layers", "resolve_layer", "goal_kind",
    "frame_inputs", "region_mass", "region_masses", "chance_levels", "pointing_game",
    "peak_categories", "bootstrap_mean", "FrameRecord", "measure_episode", "summarize_masses",
    "pointing_summary",
    "randomised_copy", "parameter_randomisation", "deletion_curve", "ROLES", "CheckpointEntry",
    "find_checkpoints", "default_checkpoints", "torch_threads", "bench",
]
