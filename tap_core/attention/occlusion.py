"""Black-box attention: how much each image region moves a policy's action, for policies whose
layers are out of reach (a served policy, a plain callable). Only `Policy.predict` is called.

    maps = occlusion(policy, rgb, instruction=[...])     # OcclusionMaps: (B, H, W), queries

Occlusion (Zeiler & Fergus, 2014) as captum's `Occlusion` computes it: a window of the frame's
mean colour slides over o_t; each pixel's value is the mean, over the windows that cover it,
of |a(occluded) - a(frame)| (the 7-D action's change, env units). It is non-negative like a
Grad-CAM map, so `tap_core.attention.regions` measures it against the segmentation the same
way. Its sanity check is `deletion_curve` below (blanking the most attended pixels against as
many random ones); parameter randomisation needs the weights, which a black box does not give.

The cost is queries: windows + 2 per frame (the frame itself, once here and once in captum),
`queries` in the result; `tap bench --only remote` measures seconds per map.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from captum.attr import Occlusion

from tap_core.errors import AnalysisError
from tap_core.policies.base import Policy, as_uint8_frames

WINDOW = 16  # pixels of the occluding square (an object is about 10-20 px at 128 px)
STRIDE = 8


@dataclass(frozen=True)
class OcclusionMaps:
    """Maps (B, H, W) float32 >= 0, the policy queries they took, and the seconds."""

    maps: np.ndarray
    queries: int
    seconds: float

    @property
    def queries_per_map(self) -> float:
        return self.queries / max(len(self.maps), 1)


def windows(size: tuple[int, int], window: int = WINDOW, stride: int = STRIDE) -> int:
    """How many occluding windows a frame of `size` takes (each one policy query)."""
    h, w = size
    return ((h - window) // stride + 1) * ((w - window) // stride + 1)


def _goal(instruction, next_obs, state, i: int, n: int) -> dict:
    out: dict = {}
    if instruction is not None:
        text = instruction if isinstance(instruction, str) else list(instruction)[i]
        out["instruction"] = [text] * n
    if next_obs is not None:
        out["next_obs"] = np.repeat(next_obs[i:i + 1], n, axis=0)
    if state is not None:
        out["state"] = np.repeat(np.asarray(state, np.float32)[i:i + 1], n, axis=0)
    return out


def occlusion(policy: Policy, rgb, *, instruction: str | Sequence[str] | None = None,
              next_obs=None, state=None, window: int = WINDOW, stride: int = STRIDE,
              per_eval: int = 32) -> OcclusionMaps:
    """Occlusion maps of o_t for each frame; `state` (B, S) for a policy that reads it."""
    frames = as_uint8_frames(rgb)
    h, w = frames.shape[1:3]
    if not (1 <= stride <= window <= min(h, w)):
        raise AnalysisError(f"an occlusion window of {window} px with stride {stride} does not "
                            f"fit {h}x{w} frames (1 <= stride <= window <= {min(h, w)})")
    nexts = None if next_obs is None else as_uint8_frames(next_obs, "next_obs")
    queries = 0
    start = time.perf_counter()
    maps = []
    for i, frame in enumerate(frames):
        a0 = np.asarray(policy.predict(frame[None], **_goal(instruction, nexts, state, i, 1)))
        queries += 1

        def moved(x: torch.Tensor, i: int = i, a0: np.ndarray = a0) -> torch.Tensor:
            nonlocal queries
            batch = x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
            a = np.asarray(policy.predict(batch, **_goal(instruction, nexts, state, i,
                                                          len(batch))))
            queries += len(batch)
            return -torch.from_numpy(np.linalg.norm(a - a0, axis=1))  # 0 for the frame itself

        x = torch.from_numpy(frame).permute(2, 0, 1)[None].double()  # (1, 3, H, W)
        fill = x.mean(dim=(2, 3), keepdim=True).expand_as(x)
        attr = Occlusion(moved).attribute(x, sliding_window_shapes=(3, window, window),
                                          strides=(3, stride, stride), baselines=fill,
                                          perturbations_per_eval=per_eval)
        maps.append(attr[0, 0].clamp_min(0).float().numpy())
    return OcclusionMaps(np.stack(maps), queries, time.perf_counter() - start)


def deletion_curve(policy: Policy, rgb, maps: np.ndarray, *, instruction=None, next_obs=None,
                   state=None, fractions: Sequence[float] = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5),
                   random_draws: int = 3, seed: int = 0) -> pd.DataFrame:
    """Faithfulness through `predict` alone: blank the top-k% attended pixels (the frame's mean
    colour) and measure the action's change (env units), against as many random pixels."""
    frames = as_uint8_frames(rgb)
    maps = np.asarray(maps, np.float32)
    if maps.shape != frames.shape[:3]:
        raise AnalysisError(f"maps {list(maps.shape)} do not match frames {list(frames.shape)}")
    nexts = None if next_obs is None else as_uint8_frames(next_obs, "next_obs")
    rng = np.random.default_rng(seed)
    n_pix = maps[0].size
    order = np.stack([np.lexsort((rng.random(n_pix), -m.ravel())) for m in maps])
    fill = frames.reshape(len(frames), -1, 3).mean(1).round().astype(np.uint8)
    goal = {k: v for k, v in (("instruction", instruction), ("next_obs", nexts),
                              ("state", state)) if v is not None}
    a0 = np.asarray(policy.predict(frames, **goal))

    def change(pixels: np.ndarray) -> float:
        blanked = frames.reshape(len(frames), n_pix, 3).copy()
        for b, idx in enumerate(pixels):
            blanked[b, idx] = fill[b]
        a = np.asarray(policy.predict(blanked.reshape(frames.shape), **goal))
        return float(np.linalg.norm(a - a0, axis=1).mean())

    rows = []
    for frac in fractions:
        k = int(round(float(frac) * n_pix))
        rand = np.mean([change(np.stack([rng.permutation(n_pix)[:k] for _ in frames]))
                        for _ in range(random_draws)])
        rows.append({"fraction": float(frac), "attended": change(order[:, :k]),
                     "random": float(rand)})
    return pd.DataFrame(rows)
