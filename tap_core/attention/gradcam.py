"""Where a TAP policy looks: Grad-CAM of a spatial layer of phi.

`gradcam` attributes one scalar of the predicted action (its magnitude along its own
direction by default) to a spatial layer of phi through captum's `LayerGradCam` and returns
raw, non-negative maps upsampled to the frame; normalising them is a display choice
(`normalise_maps`). With `next_obs` (Stage 1) phi encodes o_t and o_{t+1} in one batched call,
so the layer output is (2B, C, h, w): only the o_t half is kept. Guided Grad-CAM, Integrated
Gradients and Occlusion are there for comparison, SmoothGrad-style noise averaging as an
option.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from captum.attr import (
    GuidedBackprop,
    IntegratedGradients,
    LayerAttribution,
    LayerGradCam,
    Occlusion,
)
from torch import nn

from tap_core.attention.occlusion import occlusion
from tap_core.data.episode import Episode
from tap_core.errors import AnalysisError
from tap_core.model import Stage, TapConfig, TapPolicy, frames_to_tensor
from tap_core.policies import NativePolicy, Policy, attribution, exclusive
from tap_core.policies.attribution import parse_target
from tap_core.policies.base import state_if_read

TARGETS = attribution.TARGETS  # plus "dim:k" / "-dim:k" (parse_target)

# What each target explains, shown beside the control and printed on every exported figure.
TARGET_DEFINITIONS = {
    "translation_norm": "|a_xyz|: the size of the commanded EE translation (normalised "
                        "action), so the map explains where the arm is sent, not the gripper",
    "action_direction": "a . a/|a| over all 7 normalised dimensions; the gripper dimension "
                        "dominates |a| (about 70% of |a|^2 on Stage 2 frames)",
    "gripper": "a_6: the gripper command (1 open, 0 closed)",
    "dim": "one signed action dimension: 0-2 translation, 3-5 rotation, 6 gripper",
}


# What each layer of phi is; the default is the one the instruction has already modulated.
LAYER_DEFINITIONS = {
    "feature_act": "phi's last spatial features after FiLM (the instruction's scale and "
                   "shift in Stage 2 / BC) and GELU: what the policy reads",
    "feature_layer": "phi's last conv, before FiLM and GELU (not yet instruction-modulated)",
    "pool": "the pooled token grid (coarse)",
    "stem": "an early conv block of phi (fine, low-level)",
}


# How the colour scale of the overlays is set.
NORMALISATION_DEFINITIONS = {
    "per_map": "each map scaled to its own maximum (as in the paper's figures): shows where "
               "each model looks, not how strongly",
    "shared": "each model scaled by its own 99th percentile over the episode's frames: a "
              "model's frames compare with each other; raw magnitudes of different models "
              "are not in comparable units, so no scale is shared across models",
}
SCALE_PERCENTILE = 99.0


METHODS = ("gradcam", "guided_gradcam", "integrated_gradients", "occlusion")
PIXEL_METHODS = ("integrated_gradients", "occlusion")  # attribute input pixels, not a layer


METHOD_LABELS = {
    "gradcam": "Grad-CAM",
    "guided_gradcam": "Guided Grad-CAM",
    "integrated_gradients": "Integrated Gradients",
    "occlusion": "Occlusion",
}


NORMALISATIONS = ("per_map", "shared")


ACTION_SPACES = ("normalised", "env")


GOALS = ("next_obs", "instruction")



# ----------------------------------------------------------------------------- config
@dataclass
class AttentionConfig:
    """How a map is computed (one config for every method)."""

    target: str = "translation_norm"  # scalar to explain: TARGETS, "dim:k" (TARGET_DEFINITIONS)
    method: str = "gradcam"  # one of METHODS
    layer: str = "feature_act"  # module path inside policy.phi: post-FiLM GELU (LAYER_DEFINITIONS)
    action_space: str = "normalised"  # explain the normalised action or the env-unit action
    smoothgrad_samples: int = 0  # > 0: average the map over this many noisy copies of o_t
    smoothgrad_sigma: float = 0.1  # std of the SmoothGrad noise, in [0, 1] pixel units
    ig_steps: int = 24  # Integrated Gradients: path steps (baseline: a black frame)
    occlusion_window: int = 16  # Occlusion: side of the square patch, pixels
    occlusion_stride: int = 8  # Occlusion: stride of the patch, pixels
    batch_size: int = 64  # frames per attribution call
    seed: int = 0  # seeds the SmoothGrad noise

    def __post_init__(self) -> None:
        parse_target(self.target)  # validates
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


# ----------------------------------------------------------------------------- the scalar
class ActionScalar(nn.Module):
    """The policy followed by one scalar per example (`attribution.action_scalar`): the
    function of the input that captum attributes."""

    def __init__(self, policy: TapPolicy, target: str, action_space: str = "normalised"):
        super().__init__()
        parse_target(target)  # validates
        self.policy = policy
        self.target = target
        self.env_units = action_space == "env"

    def forward(
        self,
        obs: torch.Tensor,
        next_obs: torch.Tensor | None = None,
        instruction_ids: torch.Tensor | None = None,
    ) -> torch.Tensor:
        a = self.policy(obs, next_obs, instruction_ids)  # (B, 7) normalised
        if self.env_units:
            a = self.policy.denormalize(a, clamp=False)
        return attribution.action_scalar(a, self.target)  # (B,)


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
    if policy.stage == Stage.INVERSE_DYNAMICS:
        return "next_obs"
    if policy.stage == Stage.BEHAVIOR_CLONING:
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
    policy: TapPolicy | Policy,
    obs,
    *,
    next_obs=None,
    instruction: str | Sequence[str] | None = None,
    target: str = "action_direction",
    config: AttentionConfig | None = None,
    state=None,
) -> np.ndarray:
    """Attention maps (B, H, W) float32: raw, non-negative, frame-shaped, not normalised.

    `policy` is a TapPolicy or any `tap_core.policies.Policy` (adapters get Grad-CAM at the
    layer they name). Exactly one of `next_obs` (Stage 1) or `instruction` (Stage 2 / BC) is
    given. The method,
    layer and SmoothGrad option come from `config` (default: Grad-CAM at phi.feature_layer);
    `target` overrides config.target when config is not given. `state` (B, S): the robot
    state, for a policy without layers that reads it (a served LeRobot ACT)."""
    cfg = config or AttentionConfig(target=target)
    policy = policy.model if isinstance(policy, NativePolicy) else policy
    if not isinstance(policy, TapPolicy):
        return _adapter_gradcam(policy, obs, next_obs, instruction, cfg, state)
    layer = resolve_layer(policy, cfg.layer)
    x = as_obs(obs, policy.cfg).to(policy.action_low.device)
    nxt, ids = _goal_inputs(policy, x, next_obs, instruction)
    model = ActionScalar(policy, cfg.target, cfg.action_space)
    with exclusive(policy):  # captum hooks the shared layer and the mode is the model's
        was_training = policy.training
        policy.eval()
        try:
            chunks = []
            for s in range(0, x.shape[0], cfg.batch_size):
                sl = slice(s, s + cfg.batch_size)
                chunks.append(_attribute(model, layer, x[sl], _cut(nxt, sl), _cut(ids, sl),
                                         cfg))
        finally:
            policy.train(was_training)
    return np.concatenate(chunks).astype(np.float32)


def _adapter_gradcam(policy, obs, next_obs, instruction, cfg: AttentionConfig, state=None
                     ) -> np.ndarray:
    """Grad-CAM through the Policy interface, at the layer the adapter names (a VLA's vision
    tower, a user's own module): what any policy behind tap_core.policies gets; or occlusion
    through `predict` alone (a served policy, a callable without layers)."""
    texts = [instruction] * len(obs) if isinstance(instruction, str) else instruction
    state = state_if_read(policy, state)
    if cfg.method == "occlusion" and not cfg.smoothgrad_samples:
        return occlusion(policy, _uint8(obs), instruction=texts,
                         next_obs=None if next_obs is None else _uint8(next_obs), state=state,
                         window=cfg.occlusion_window, stride=cfg.occlusion_stride).maps
    if cfg.method != "gradcam" or cfg.smoothgrad_samples:
        raise AnalysisError(f"{cfg.method} (and SmoothGrad) need a native TAP policy; "
                            f"{getattr(policy, 'name', 'this policy')} supports Grad-CAM "
                            "(where it names a layer) and occlusion")
    return attribution.gradcam(policy, _uint8(obs), instruction=texts,
                             next_obs=None if next_obs is None else _uint8(next_obs),
                             target=cfg.target, action_space=cfg.action_space,
                             batch_size=cfg.batch_size, state=state)


def _uint8(frames) -> np.ndarray:
    """Frames as uint8 (B, H, W, 3): adapters take what the camera gives."""
    if isinstance(frames, torch.Tensor) and frames.is_floating_point():
        frames = (frames.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1)
    return np.asarray(frames, dtype=np.uint8)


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


def percentile_scale(maps: np.ndarray | Sequence[np.ndarray]) -> float:
    """The 99th percentile of every pixel of `maps` (one model's maps over an episode): the
    value the 'shared' colour scale maps to 1."""
    values = np.concatenate([np.asarray(m, np.float32).ravel() for m in maps]) if len(maps) else []
    return float(np.percentile(values, SCALE_PERCENTILE)) if len(values) else 0.0


def normalise_maps(maps: Sequence[np.ndarray], mode: str = "per_map",
                   scales: Sequence[float] | None = None) -> list[np.ndarray]:
    """Display scaling to [0, 1] (NORMALISATION_DEFINITIONS): 'per_map' divides each map by
    its own max; 'shared' divides each by its model's scale (`scales`, one per map, from
    `percentile_scale` over the episode; by default each array's own 99th percentile, so a
    (T, H, W) stack of one model is scaled over its frames), clipped to 1."""
    if mode not in NORMALISATIONS:
        raise AnalysisError(f"normalisation {mode!r} is not one of {', '.join(NORMALISATIONS)}")
    maps = [np.asarray(m, dtype=np.float32) for m in maps]
    if mode == "shared":
        if scales is None:
            scales = [percentile_scale([m]) for m in maps]
        if len(scales) != len(maps):
            raise AnalysisError(f"{len(scales)} scales for {len(maps)} maps")
        return [np.clip(m / s, 0.0, 1.0) if s > 0 else np.zeros_like(m)
                for m, s in zip(maps, scales, strict=True)]
    return [m / float(m.max()) if m.size and m.max() > 0 else np.zeros_like(m) for m in maps]


def describe_attention(config: AttentionConfig, normalisation: str) -> str:
    """One caption line: method, layer, target and colour scale, with their definitions (each
    exported figure carries it so that a reader knows what the map explains)."""
    kind = parse_target(config.target)[0]
    if config.method in PIXEL_METHODS:
        where = "over the input pixels"
    else:
        layer = config.layer.removeprefix("phi.")
        layer_text = LAYER_DEFINITIONS.get(layer.split(".")[0], "a spatial layer of phi")
        where = f"at phi.{layer} ({layer_text})"
    return (f"{METHOD_LABELS[config.method]} {where}; target {config.target} "
            f"({TARGET_DEFINITIONS[kind]}); colour: {NORMALISATION_DEFINITIONS[normalisation]}")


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
    state = np.asarray(episode.states)[list(frames)]  # for a policy that reads it
    if kind == "next_obs":
        return gradcam(policy, obs, next_obs=nxt, config=config, state=state)
    text = episode.instruction if instruction is None else instruction
    return gradcam(policy, obs, instruction=text, config=config, state=state)
