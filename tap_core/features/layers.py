"""The four layers a dictionary is learned on, read off a TapPolicy and edited in place by
forward hooks (so a spliced reconstruction, a steering vector or an ablation reaches the
action through the model's own forward):

- `phi_map`: phi's spatial feature map (B, C, h, w), one row per position (the output of
  `phi.feature_act`, the Grad-CAM layer's activation);
- `phi_pooled`: that map's mean over positions (B, C); an edit of it shifts every position
  by the same vector (the keypoints, a softmax over positions per channel, do not move);
- `keypoints`: the spatial-softmax keypoints (B, 2C), the input of `phi.keypoint_proj`;
- `readout`: f_theta's readout (B, D), the action head's input.

phi runs on o_t (and, for Stage 1, on o_{t+1} as the goal): an edit applies to both."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch

from tap_core.errors import ConfigError
from tap_core.features.data import EpisodeFrames
from tap_core.model import Stage, TapPolicy, frames_to_tensor

LAYERS = ("phi_map", "phi_pooled", "keypoints", "readout")
SPATIAL = ("phi_map",)  # layers with one row per position of the frame

Edit = Callable[[torch.Tensor], torch.Tensor]  # a layer's rows (N, d) -> edited rows


def check_layer(layer: str) -> str:
    if layer not in LAYERS:
        raise ConfigError(f"no layer {layer!r}; choose from {', '.join(LAYERS)}")
    return layer


def width(policy: TapPolicy, layer: str) -> int:
    """A layer's row width."""
    c = policy.cfg.feature_channels
    return {"phi_map": c, "phi_pooled": c, "keypoints": 2 * c,
            "readout": policy.cfg.d_model}[check_layer(layer)]


def _map_edit(fmap: torch.Tensor, layer: str, fn: Edit) -> torch.Tensor:
    b, c, h, w = fmap.shape
    if layer == "phi_map":
        rows = fmap.permute(0, 2, 3, 1).reshape(b * h * w, c)
        return fn(rows).reshape(b, h, w, c).permute(0, 3, 1, 2)
    pooled = fmap.mean(dim=(2, 3))
    return fmap + (fn(pooled) - pooled)[:, :, None, None]


@contextmanager
def edited(policy: TapPolicy, layer: str, fn: Edit) -> Iterator[None]:
    """Within the block, the policy's forward passes `layer`'s rows through `fn`."""
    check_layer(layer)
    if layer in ("phi_map", "phi_pooled"):
        handle = policy.phi.feature_act.register_forward_hook(
            lambda _m, _i, out: _map_edit(out, layer, fn))
    elif layer == "keypoints":
        handle = policy.phi.keypoint_proj.register_forward_pre_hook(
            lambda _m, args: (fn(args[0]), *args[1:]))
    else:
        handle = policy.f_theta.register_forward_hook(lambda _m, _i, out: fn(out))
    try:
        yield
    finally:
        handle.remove()


def goals(policy: TapPolicy, ep: EpisodeFrames, lo: int, hi: int):
    """The goal of frames lo .. hi-1: the next frames (Stage 1) or the instruction."""
    if policy.stage == Stage.INVERSE_DYNAMICS:
        return frames_to_tensor(ep.frames[lo + 1: hi + 1])
    return [ep.instruction] * (hi - lo)


@torch.no_grad()
def forward(policy: TapPolicy, obs: torch.Tensor, goal: torch.Tensor | list[str]
            ) -> torch.Tensor:
    """Normalised actions (B, 7): `goal` is o_{t+1} (B, 3, H, W) for Stage 1, else one
    instruction per frame."""
    if policy.stage == Stage.INVERSE_DYNAMICS:
        if not isinstance(goal, torch.Tensor):
            raise ConfigError("a Stage 1 policy's goal is the next frame")
        return policy(obs, next_obs=goal)
    return policy(obs, instruction_ids=policy.encode_instruction(list(goal)))


@torch.no_grad()
def capture(policy: TapPolicy, obs: torch.Tensor, goal: torch.Tensor | list[str]
            ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Every layer's rows on the frames `obs` (phi_map: (B, h*w, C)) and the actions (B, 7);
    for Stage 1 the rows are those of o_t, not of the goal frame."""
    seen: dict[str, torch.Tensor] = {}
    b = len(obs)

    def keep(layer: str) -> Edit:
        def fn(rows: torch.Tensor) -> torch.Tensor:
            seen.setdefault(layer, rows.detach().clone())
            return rows
        return fn

    with edited(policy, "phi_map", keep("phi_map")), edited(policy, "phi_pooled",
                                                            keep("phi_pooled")), \
            edited(policy, "keypoints", keep("keypoints")), edited(policy, "readout",
                                                                   keep("readout")):
        actions = forward(policy, obs, goal)
    out = {k: v[:b] if k != "phi_map" else v[: b * _positions(policy)] for k, v in seen.items()}
    out["phi_map"] = out["phi_map"].reshape(b, _positions(policy), -1)
    return out, actions


def _positions(policy: TapPolicy) -> int:
    return policy.cfg.feature_grid ** 2
