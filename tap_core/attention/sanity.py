"""Sanity checks of the maps themselves (Adebayo et al., 2018): model-parameter randomisation
and a deletion curve against random pixels, for any policy whose `attribution()` names a layer.

Both run through the `Policy` interface: the deletion curve blanks pixels of the attribution
input and reads the attribution forward's actions; the randomisation re-initialises, output
side first, the parts the policy's `AttributionSpec.cascade` names (TapPolicy: head, f_theta,
psi, phi; the Qwen2.5-VL adapter: lm_head, the language model, the vision merger, the vision
blocks, the patch embedding). The randomisation works in place on the loaded policy and puts
every weight back afterwards (a copy of a 3B model would double its memory)."""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator, Sequence

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from scipy.stats import spearmanr
from torch import nn

from tap_core.attention.gradcam import AttentionConfig, gradcam
from tap_core.errors import AnalysisError
from tap_core.model import TapPolicy
from tap_core.policies import NativePolicy, Policy
from tap_core.policies.native import CASCADE

Part = tuple[str, nn.Module]


# ----------------------------------------------------------------------------- randomisation
def reinitialise_(module: nn.Module) -> None:
    """Re-initialise every parameter of `module` in place from the current torch RNG: modules
    with `reset_parameters` use their own initialiser; bare parameters that are all positive
    (temperatures, scales) are drawn log-uniform in [1/2, 2], other bare ones N(0, 0.02)."""
    for m in module.modules():
        reset = getattr(m, "reset_parameters", None) or getattr(m, "_reset_parameters", None)
        if reset is not None:
            reset()
            continue
        for param in m.parameters(recurse=False):
            with torch.no_grad():
                if bool((param > 0).all()):
                    param.uniform_(-np.log(2.0), np.log(2.0)).exp_()
                else:
                    nn.init.normal_(param, std=0.02)


def cascade(policy: TapPolicy | Policy, layer: str | None = None) -> list[Part]:
    """The (name, module) parts the randomisation re-initialises, output side first."""
    if isinstance(policy, TapPolicy):
        policy = NativePolicy(policy)
    parts = list(policy.attribution(layer).cascade)
    if not parts:
        raise AnalysisError(f"policy {getattr(policy, 'name', policy)!r} names no parts to "
                            "randomise (AttributionSpec.cascade is empty)")
    return parts


def randomised_copy(policy: TapPolicy, parts: Sequence[str], seed: int = 0) -> TapPolicy:
    """A copy of the policy with the named parts re-initialised (global RNG left untouched)."""
    unknown = [p for p in parts if p not in CASCADE]
    if unknown:
        raise AnalysisError(f"unknown part {unknown[0]!r}; allowed: {', '.join(CASCADE)}")
    twin = copy.deepcopy(policy)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for part in parts:
            reinitialise_(getattr(twin, part))
    return twin.eval()


@contextlib.contextmanager
def randomised(parts: Sequence[Part], seed: int = 0) -> Iterator[None]:
    """Re-initialise `parts` in place for the duration of the block, then restore every weight
    (and buffer) exactly; the global RNG is left untouched."""
    saved = [{k: v.detach().clone() for k, v in m.state_dict().items()} for _, m in parts]
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            for _, module in parts:
                reinitialise_(module)
        yield
    finally:
        for (_, module), state in zip(parts, saved, strict=True):
            module.load_state_dict(state)


def _rank_corr(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.ravel(), b.ravel()
    if np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(spearmanr(a, b).statistic)


def parameter_randomisation(
    policy: TapPolicy | Policy, obs, *, next_obs=None, instruction=None,
    config: AttentionConfig | None = None, seed: int = 0,
) -> pd.DataFrame:
    """Cascading model-parameter randomisation (Adebayo et al., 2018): Spearman rank
    correlation between the trained policy's maps and maps after re-initialising the parts
    from the output down (`cascade`). Maps that depend on the weights fall towards 0."""
    goal = dict(next_obs=next_obs, instruction=instruction, config=config)
    base = gradcam(policy, obs, **goal)
    parts = cascade(policy)
    rows = []
    for depth in range(1, len(parts) + 1):
        with randomised(parts[:depth], seed):
            maps = gradcam(policy, obs, **goal)
        rhos = [_rank_corr(a, b) for a, b in zip(base, maps, strict=True)]
        rows.append({"randomised": " + ".join(n for n, _ in parts[:depth]),
                     "rank_correlation": float("nan") if np.isnan(rhos).all()
                     else float(np.nanmean(rhos)), "frames": len(rhos)})
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------- deletion
def deletion_curve(
    policy: TapPolicy | Policy, obs, cams: np.ndarray, *, next_obs=None, instruction=None,
    fractions: Sequence[float] = (0.0, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5),
    random_draws: int = 3, seed: int = 0, layer: str | None = None,
) -> pd.DataFrame:
    """Faithfulness: blank the top-k% attended pixels of o_t (fill: the frame's mean colour)
    and measure the change of the normalised action, against as many random pixels.

    Pixels are those of the policy's input (`attribution().inputs`): maps at another size (a
    VLA resizes the camera frame) are resized to it first."""
    if isinstance(policy, TapPolicy):
        policy = NativePolicy(policy)
    spec = policy.attribution(layer)
    x, goal = spec.inputs(obs, instruction=instruction, next_obs=next_obs)
    cams = _on_input_grid(np.asarray(cams, np.float32), x)
    rng = np.random.default_rng(seed)
    n_pix = cams[0].size
    # rank pixels by attention; random keys break ties (flat regions) without a spatial bias
    order = np.stack([np.lexsort((rng.random(n_pix), -c.ravel())) for c in cams])
    with torch.no_grad():
        a0 = spec.forward(x, goal)
        fill = x.mean(dim=(2, 3), keepdim=True).expand_as(x)
        rows = []
        for frac in fractions:
            k = int(round(float(frac) * n_pix))
            top = _action_change(spec, x, fill, order[:, :k], goal, a0)
            rand = np.mean([
                _action_change(spec, x, fill, np.stack([rng.permutation(n_pix)[:k]
                                                       for _ in cams]), goal, a0)
                for _ in range(random_draws)])
            rows.append({"fraction": float(frac), "attended": top, "random": float(rand)})
    return pd.DataFrame(rows)


def _on_input_grid(cams: np.ndarray, x: torch.Tensor) -> np.ndarray:
    """Maps (B, h, w) for the B input frames, resized to the input's (H, W) if need be."""
    if cams.ndim != 3 or cams.shape[0] != x.shape[0]:
        raise AnalysisError(f"maps {list(cams.shape)} do not match frames {list(x.shape)}")
    if cams.shape[1:] == tuple(x.shape[-2:]):
        return cams
    resized = F.interpolate(torch.from_numpy(cams)[:, None], tuple(x.shape[-2:]),
                            mode="bilinear")
    return resized[:, 0].numpy()


def _action_change(spec, x, fill, pixels: np.ndarray, goal, a0) -> float:
    mask = torch.zeros(x.shape[0], x.shape[-2] * x.shape[-1], dtype=torch.bool)
    if pixels.size:
        mask.scatter_(1, torch.as_tensor(pixels, dtype=torch.long), True)
    mask = mask.view(x.shape[0], 1, *x.shape[-2:]).to(x.device)
    blanked = torch.where(mask, fill, x)
    return float((spec.forward(blanked, goal) - a0).float().norm(dim=1).mean())
