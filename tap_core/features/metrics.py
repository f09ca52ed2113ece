"""How well a dictionary stands in for its layer: the fraction of variance it explains on
held-out episodes' frames, its L0 (active features per row), its dead features (never active
on any frame), and the policy's action with the reconstruction spliced in against the
unspliced action, beside the same with the layer's mean spliced in (what no information
costs), so `recovered` = 1 - spliced / mean-ablated is the share of the action kept. Where
the action cannot be had again from an edited layer (a served policy) the action columns are
empty and `action_from` says why; otherwise it names how the action was regenerated (the
native forward, a qwen_fast policy's FAST generation)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from tap_core.features.collect import Activations, batches
from tap_core.features.data import EpisodeFrames
from tap_core.features.readers import reader_of
from tap_core.features.sae import TopKSAE
from tap_core.model import TapPolicy

COLUMNS = ["model", "layer", "d_in", "n_features", "k", "fve", "l0", "dead", "action_err",
           "mean_ablation_err", "recovered", "action_from"]


@torch.no_grad()
def reconstruction(sae: TopKSAE, x: np.ndarray, batch: int = 8192) -> dict[str, float]:
    """FVE and mean L0 of rows x (N, d), and the share of features never active on them."""
    sse = l0 = 0.0
    fired = torch.zeros(sae.cfg.n_features, dtype=torch.bool)
    rows = torch.as_tensor(np.asarray(x, np.float32))
    for lo in range(0, len(rows), batch):
        xb = rows[lo: lo + batch]
        z = sae.encode(xb)
        sse += float((xb - sae.decode(z)).pow(2).sum())
        l0 += float((z > 0).sum())
        fired |= (z > 0).any(0)
    sst = float((rows - rows.mean(0)).pow(2).sum())
    return {"fve": 1.0 - sse / max(sst, 1e-12), "l0": l0 / max(len(rows), 1),
            "dead": float((~fired).float().mean())}


@torch.no_grad()
def action_error(reader, layer: str, edit: Callable[[torch.Tensor], torch.Tensor],
                 episodes: Sequence[EpisodeFrames]) -> float:
    """Mean L2 distance, in normalised action units, of the action with `edit` applied to
    the layer from the action without it, over the episodes' frames (`reader`: a reader of
    tap_core.features.readers, or a TapPolicy)."""
    if isinstance(reader, TapPolicy):
        reader = reader_of(reader)
    total, n = 0.0, 0
    for ep, lo, hi in batches(episodes, reader.batch):
        base = reader.act(ep, lo, hi)
        out = reader.act(ep, lo, hi, layer, edit)
        total += float((out - base).norm(dim=1).sum())
        n += len(base)
    return total / max(n, 1)


def layer_row(reader, acts: Activations, layer: str, sae: TopKSAE,
              test: np.ndarray, episodes: Sequence[EpisodeFrames], codes: np.ndarray) -> dict:
    """One row of the reconstruction table: held-out FVE, L0, dead (never active on any
    frame: `codes` are the per-frame codes of every frame, `encode_frames`) and the spliced
    action error on the held-out episodes (NaN where the reader cannot splice)."""
    if isinstance(reader, TapPolicy):
        reader = reader_of(reader)
    x = acts.layers[layer]
    held = x[test]
    rec = reconstruction(sae, held.reshape(-1, held.shape[-1]).astype(np.float32))
    rec["dead"] = float((codes.max(0) <= 0).mean())
    spliced = ablated = float("nan")
    if reader.splices:
        train = x[~test]
        mean = torch.as_tensor(train.reshape(-1, train.shape[-1]).astype(np.float32).mean(0))
        keep = set(acts.frames.loc[test, "episode"])
        chosen = [e for i, e in enumerate(episodes) if i in keep]
        spliced = action_error(reader, layer, lambda r: sae(r.float()).to(r.dtype), chosen)
        ablated = action_error(reader, layer, lambda r: mean.to(r).expand_as(r), chosen)
    return {"model": acts.model, "layer": layer, "d_in": sae.cfg.d_in,
            "n_features": sae.cfg.n_features, "k": sae.cfg.k, **rec, "action_err": spliced,
            "mean_ablation_err": ablated,
            "recovered": 1.0 - spliced / ablated if ablated > 0 else float("nan"),
            "action_from": reader.action_from}
