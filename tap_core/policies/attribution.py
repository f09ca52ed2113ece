"""Grad-CAM over the `Policy` interface: any policy whose `attribution()` names a layer.

    maps = gradcam(policy, rgb, next_obs=rgb_next)               # (B, H, W), raw, >= 0
    maps = gradcam(policy, rgb, instruction=["put the carrot ..."], target="gripper")

Grad-CAM (Selvaraju et al., 2017) as captum's LayerGradCam computes it: the layer's activation
A (B, C, h, w) and the gradient G of one scalar per frame; weights = G averaged over (h, w);
map = ReLU(sum_c weights_c A_c), bilinearly upsampled to the frame (align_corners False), then
clamped at 0. Here A and G come from a forward hook and `torch.autograd.grad`, and go through
the spec's `to_grid` first, so token layers (a ViT's patch tokens) work like conv maps. For
the native TapPolicy this reproduces `tap_core.attention.gradcam.gradcam` with its default
config (tested to allclose).

The scalar (`target`) is computed from the spec's differentiable actions:
- "action_direction": a . stop_grad(a / |a|), the action's magnitude along its own direction;
- "translation_norm": |a[:3]|;   "gripper": a[6];   "dim:k" / "-dim:k": +-a[k].
`action_space` "normalised" explains the action in the policy's normalised units ([-1, 1] for
TapPolicy and FAST), "env" in the environment's.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from tap_core.errors import AnalysisError
from tap_core.model import ACTION_DIM
from tap_core.policies.base import ACTION_SPACES, AttributionSpec, Policy, exclusive

TARGETS = ("action_direction", "translation_norm", "gripper")  # plus "dim:k" / "-dim:k"
_EPS = 1e-12


def parse_target(target: str) -> tuple[str, int | None, float]:
    """(kind, action dimension, sign) of a target name; AnalysisError on anything else."""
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
        f"k in 0..{ACTION_DIM - 1} (a signed action dimension)")


def action_scalar(actions: torch.Tensor, target: str = "action_direction") -> torch.Tensor:
    """One differentiable scalar per row of actions (B, 7): what an attribution explains."""
    kind, dim, sign = parse_target(target)
    a = actions
    if kind == "action_direction":
        direction = a.detach() / a.detach().norm(dim=1, keepdim=True).clamp_min(_EPS)
        return (a * direction).sum(dim=1)
    if kind == "translation_norm":
        return (a[:, :3].pow(2).sum(dim=1) + _EPS).sqrt()
    if kind == "gripper":
        return a[:, ACTION_DIM - 1]
    return sign * a[:, dim]


@contextlib.contextmanager
def capture(spec: AttributionSpec):
    """Hook `spec.module`; yields a list that receives `spec.select(output)` of each call."""
    seen: list[torch.Tensor] = []

    def hook(_module, _inputs, output):
        seen.append(spec.select(output))  # select now: callers may mutate the output later

    handle = spec.module.register_forward_hook(hook)
    try:
        yield seen
    finally:
        handle.remove()


def scalar_and_activation(spec: AttributionSpec, x: torch.Tensor, goal, target: str,
                          action_space: str = "normalised"):
    """Run the spec's forward with the layer hooked: (scalar (B,), activation tensor)."""
    if action_space not in ACTION_SPACES:
        raise AnalysisError(f"action_space {action_space!r} is not one of "
                            f"{', '.join(ACTION_SPACES)}")
    with capture(spec) as seen, torch.enable_grad():
        actions = spec.forward(x, goal)
        if action_space == "env" and spec.action_space == "normalised":
            actions = spec.to_env(actions)
        elif action_space == "normalised" and spec.action_space == "env":
            raise AnalysisError("this policy's attribution forward returns env-unit actions "
                                "only; use action_space='env'")
        scalar = action_scalar(actions, target)
    if len(seen) != 1:
        raise AnalysisError(f"layer {spec.layer or spec.module.__class__.__name__} ran "
                            f"{len(seen)} times in one forward; Grad-CAM needs exactly one call "
                            "(batch o_t and o_t+1 into one call and split)")
    return scalar, seen[0]


def gradcam_grid(spec: AttributionSpec, x: torch.Tensor, goal, *,
                 target: str = "action_direction", action_space: str = "normalised"
                 ) -> torch.Tensor:
    """Grad-CAM on the layer's own grid (B, 1, h, w), after ReLU, before upsampling."""
    b = x.shape[0]
    scalar, act = scalar_and_activation(spec, x, goal, target, action_space)
    if not act.requires_grad:
        raise AnalysisError(f"layer {spec.layer} is not on the gradient path of the actions")
    (grad,) = torch.autograd.grad(scalar.sum(), act)
    a_grid = spec.to_grid(act.detach(), b).float()  # (B, C, h, w)
    g_grid = spec.to_grid(grad, b).float()
    if a_grid.ndim != 4 or a_grid.shape[0] != b or g_grid.shape != a_grid.shape:
        raise AnalysisError(f"to_grid gave {list(a_grid.shape)}; expected (B={b}, C, h, w)")
    weights = g_grid.mean(dim=(2, 3), keepdim=True)  # (B, C, 1, 1)
    return (weights * a_grid).sum(dim=1, keepdim=True).clamp_min(0.0)  # (B, 1, h, w)


def gradcam(
    policy: Policy,
    rgb,
    *,
    instruction: str | Sequence[str] | None = None,
    next_obs=None,
    target: str = "action_direction",
    layer: str | None = None,
    action_space: str = "normalised",
    batch_size: int = 64,
    size: tuple[int, int] | None = None,
    state=None,
) -> np.ndarray:
    """Grad-CAM maps (B, H, W) float32: raw, non-negative, not normalised per map.

    `rgb` (B, H, W, 3) uint8 (the native policy also takes float (B, 3, H, W) in [0, 1]);
    exactly one goal. Maps are upsampled to `size`, by default the frames' own (H, W). A
    policy with `served_gradcam` (a served one) computes them on its server, with `state`
    (B, S) where it reads the robot state."""
    parse_target(target)
    if batch_size < 1:
        raise AnalysisError(f"batch_size must be >= 1, got {batch_size}")
    served = getattr(policy, "served_gradcam", None)
    if served is not None:  # a served policy: computed where its weights are
        return served(rgb, instruction=instruction, next_obs=next_obs, state=state,
                      target=target, layer=layer, action_space=action_space, size=size)
    spec = policy.attribution(layer)
    x, goal = spec.inputs(rgb, instruction=instruction, next_obs=next_obs)
    out_size = tuple(size) if size is not None else _frame_size(rgb)
    chunks = []
    with exclusive(policy):  # the layer's hook must see this thread's forwards only
        for s in range(0, x.shape[0], batch_size):
            sl = slice(s, s + batch_size)
            cam = gradcam_grid(spec, x[sl], _slice_goal(goal, sl, x.shape[0]), target=target,
                               action_space=action_space)
            cam = F.interpolate(cam, out_size, mode="bilinear")
            chunks.append(cam[:, 0].clamp_min(0.0).detach().cpu().numpy())
    return np.concatenate(chunks).astype(np.float32)


def _frame_size(rgb) -> tuple[int, int]:
    arr = rgb if isinstance(rgb, torch.Tensor) else np.asarray(rgb)
    if isinstance(arr, torch.Tensor) and arr.is_floating_point():
        return tuple(arr.shape[-2:])  # float (B, 3, H, W)
    return tuple(arr.shape[-3:-1])  # uint8 (B, H, W, 3) / (H, W, 3)


def _slice_goal(goal, sl: slice, batch: int):
    """Slice every batch-leading tensor / list in a goal (tuples, dicts, objects with
    `slice(sl)`), leaving everything else as it is."""
    if sl.start == 0 and (sl.stop or 0) >= batch:
        return goal
    if hasattr(goal, "slice"):
        return goal.slice(sl)
    if isinstance(goal, torch.Tensor | np.ndarray | list) and len(goal) == batch:
        return goal[sl]
    if isinstance(goal, tuple):
        return tuple(_slice_goal(g, sl, batch) for g in goal)
    if isinstance(goal, dict):
        return {k: _slice_goal(v, sl, batch) for k, v in goal.items()}
    return goal


__all__ = ["gradcam", "gradcam_grid", "action_scalar", "parse_target", "capture",
           "scalar_and_activation", "TARGETS"]
