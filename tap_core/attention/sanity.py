"""Sanity checks of the maps themselves (Adebayo et al., 2018): model-parameter randomisation
and a deletion curve against random pixels."""

from __future__ import annotations

import copy
from collections.abc import Sequence

import numpy as np
import pandas as pd
import torch
from scipy.stats import spearmanr
from torch import nn

from tap_core.attention.gradcam import AttentionConfig, _goal_inputs, as_obs, gradcam
from tap_core.errors import AnalysisError
from tap_core.model import TapPolicy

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
        if "phi" in parts:  # a softmax temperature must stay > 0: log-uniform in [1/2, 2]
            with torch.no_grad():
                twin.phi.temperature.uniform_(-np.log(2.0), np.log(2.0)).exp_()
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
