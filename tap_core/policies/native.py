"""The native TapPolicy behind the `Policy` interface (spec kind `tap`).

    policy = NativePolicy.from_checkpoint("runs/stage2/final.safetensors")
    policy = NativePolicy(tap_policy)                 # an in-memory TapPolicy
    policy = load_policy("tap:runs/stage2/final")     # the same, through the registry

Conditioning follows the checkpoint's stage: inverse_dynamics reads next_obs, behavior_cloning
reads the instruction, an untrained policy either. Attribution hooks a spatial layer of phi
(default `feature_act`, the layer `tap_core.attention.gradcam` defaults to); its forward is the
policy's own `forward` in normalised action space, exactly what that module's ActionScalar wraps.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from tap_core.checkpoint import load, paths
from tap_core.errors import AnalysisError, ConfigError
from tap_core.model import Stage, TapPolicy, frames_to_tensor
from tap_core.policies.base import (
    EITHER,
    INSTRUCTION,
    NEXT_OBS,
    AttributionSpec,
    PolicyInputError,
    as_instructions,
    as_uint8_frames,
    check_goal,
    exclusive,
    register_kind,
)

# phi's features after the instruction's FiLM and the GELU: what the attention page defaults to
DEFAULT_LAYER = "feature_act"
STAGE_CONDITIONING = {Stage.INVERSE_DYNAMICS: NEXT_OBS, Stage.BEHAVIOR_CLONING: INSTRUCTION}


def spatial_layers(policy: TapPolicy) -> list[str]:
    """Module paths inside policy.phi whose output is a (B, C, h, w) map."""
    return [f"stem.{i}" for i in range(len(policy.phi.stem))] + [
        "feature_layer", "feature_act", "pool"]


CASCADE = ("head", "f_theta", "psi", "phi")  # TapPolicy's parts, output side first


class NativePolicy:
    """A TapPolicy as a `Policy`."""

    def __init__(self, policy: TapPolicy, name: str | None = None):
        if not isinstance(policy, TapPolicy):
            raise ConfigError(f"NativePolicy wraps a TapPolicy, got {type(policy).__name__}")
        self.model = policy.eval()
        self.name = name or f"tap-{policy.stage}"
        self.conditioning = STAGE_CONDITIONING.get(policy.stage, EITHER)
        size = policy.cfg.image_size
        self.input_size = (size, size)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, name: str | None = None,
                        map_location: str = "cpu") -> NativePolicy:
        policy = load(path, map_location=map_location)
        return cls(policy, name or paths(path)[0].stem)

    @property
    def device(self) -> torch.device:
        return self.model.action_low.device

    def __repr__(self) -> str:
        return (f"NativePolicy({self.name!r}, stage={self.model.stage!r}, "
                f"input_size={self.input_size})")

    # ------------------------------------------------------------------ predict
    def _frames(self, frames, name: str, allow_float: bool) -> torch.Tensor:
        """uint8 (B, H, W, 3) -> float (B, 3, H, W); with allow_float, float tensors
        (B, 3, H, W) in [0, 1] (what tap_core.attention.gradcam takes) pass through."""
        if allow_float and isinstance(frames, torch.Tensor) and frames.is_floating_point():
            x = frames if frames.ndim == 4 else frames[None]
            size = self.input_size
            if tuple(x.shape[1:]) != (3, *size):
                raise PolicyInputError(f"{name} float frames must be [B, 3, {size[0]}, "
                                       f"{size[1]}], got {list(x.shape)}")
            return x.float().to(self.device)
        return frames_to_tensor(as_uint8_frames(frames, name, self.input_size)).to(self.device)

    def _inputs(self, rgb, instruction, next_obs, allow_float: bool = False):
        x = self._frames(rgb, "rgb", allow_float)
        kind = check_goal(self, x.shape[0], instruction, next_obs)
        if kind == "next_obs":
            nxt = self._frames(next_obs, "next_obs", allow_float)
            if nxt.shape != x.shape:
                raise PolicyInputError(f"next_obs {list(nxt.shape)} != rgb {list(x.shape)}")
            return x, (nxt, None)
        texts = as_instructions(instruction, x.shape[0])
        if any(not t.strip() for t in texts):
            raise PolicyInputError("empty instruction: a Stage 2 / BC policy needs its text")
        return x, (None, self.model.encode_instruction(texts))

    def predict(self, rgb, *, instruction=None, next_obs=None) -> np.ndarray:
        x, (nxt, ids) = self._inputs(rgb, instruction, next_obs)
        with exclusive(self), torch.inference_mode():
            actions = self.model.denormalize(self.model(x, nxt, ids))
        return actions.float().cpu().numpy()

    # ------------------------------------------------------------------ attribution
    def attribution(self, layer: str | None = None) -> AttributionSpec:
        name = (layer or DEFAULT_LAYER).removeprefix("phi.")
        allowed = spatial_layers(self.model)
        if name not in allowed:
            raise AnalysisError(f"unknown layer {layer!r}; allowed spatial layers of phi: "
                                f"{', '.join(allowed)}")
        model = self.model

        def inputs(rgb, *, instruction=None, next_obs=None):
            return self._inputs(rgb, instruction, next_obs, allow_float=True)

        def forward(x: torch.Tensor, goal) -> torch.Tensor:
            nxt, ids = goal
            return model(x, nxt, ids)  # (B, 7) normalised

        def to_grid(t: torch.Tensor, batch: int) -> torch.Tensor:
            # Stage 1 runs phi once on [o_t ; o_{t+1}]: keep the o_t half
            if t.shape[0] == 2 * batch:
                t = t[:batch]
            if t.ndim != 4 or t.shape[0] != batch:
                raise AnalysisError(f"layer output of shape {list(t.shape)} is not a "
                                    f"(B, C, h, w) map of {batch} frames")
            return t

        def to_env(a: torch.Tensor) -> torch.Tensor:
            return model.denormalize(a, clamp=False)

        return AttributionSpec(module=model.phi.get_submodule(name), inputs=inputs,
                               forward=forward, to_grid=to_grid, to_env=to_env,
                               action_space="normalised", layer=f"phi.{name}",
                               cascade=tuple((p, getattr(model, p)) for p in CASCADE))


@register_kind("tap")
def load_tap(path: str, name: str | None = None, device: str = "cpu") -> NativePolicy:
    """`tap:PATH[?name=...&device=cpu]`: a native checkpoint (.safetensors, .json or stem)."""
    return NativePolicy.from_checkpoint(path, name=name, map_location=device)


__all__ = ["NativePolicy", "load_tap", "spatial_layers", "STAGE_CONDITIONING", "CASCADE"]
