"""What `tap features report` prints and `steer --auto` picks, read from a dictionary folder
written by `tap features train`: the reconstruction table, each model's top features with
their correlations and generality, the generality summary per model and layer, the matching
of features across models, and the features whose steering a correlation predicts the effect
of.

Matching: for each live feature of model A, the largest |cosine| between its decoder direction
and any live feature's of B on the same layer (the layers share their units: Stage 2 starts
from Stage 1's weights, BC from scratch); matched at cosine >= MATCHED, beside what random
directions of the layer's width give (`chance`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch

from tap_core.errors import ConfigError
from tap_core.features.describe import summary
from tap_core.features.pipeline import FEATURES, RECON
from tap_core.features.sae import load_sae
from tap_core.features.steer import MEASURES

STEERABLE = ("ee_vx", "ee_vy", "ee_vz", "gripper", "gripper_v", "ee_z", "a_dx", "a_dy", "a_dz",
             "a_gripper")  # quantities a closed-loop run measures directly


def tables(folder: str | Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The reconstruction table and the feature table of a dictionary folder."""
    folder = Path(folder)
    try:
        return pd.read_csv(folder / RECON), pd.read_csv(folder / FEATURES)
    except (OSError, ValueError) as err:
        raise ConfigError(f"{folder}: no dictionaries here ({err}); run `tap features train`"
                          ) from err


def markdown_table(df: pd.DataFrame) -> str:
    """A DataFrame as a Markdown table, floats to 3 significant digits."""
    cells = df.astype(object).where(df.notna(), "")
    head = "| " + " | ".join(map(str, df.columns)) + " |\n|" + "---|" * len(df.columns)
    body = ["| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in row) + " |"
            for row in cells.itertuples(index=False)]
    return "\n".join([head, *body])


def reconstruction_markdown(recon: pd.DataFrame) -> str:
    """The reconstruction table; `action_from` (how the spliced action was had, or why it was
    not) where the folder records it."""
    cols = ["model", "layer", "n_features", "k", "fve", "l0", "dead", "action_err",
            "mean_ablation_err", "recovered", "kept"]
    return markdown_table(recon[cols + [c for c in ("action_from",) if c in recon]])


def top_features(feats: pd.DataFrame, model: str, n: int = 5) -> pd.DataFrame:
    """A model's n live features per layer most correlated with a state quantity."""
    mine = feats[(feats.model == model) & (feats.fires > 0)].copy()
    mine["abs_r"] = mine["r_state"].abs()
    top = mine.sort_values("abs_r", ascending=False).groupby("layer", sort=False).head(n)
    return top[["layer", "feature", "fires", "best_state", "r_state", "best_action", "r_action",
                "top_episodes", "top_tasks", "top_scenarios", "effective_episodes"]]


def generality_table(feats: pd.DataFrame) -> pd.DataFrame:
    """Per model and layer, the generality summary of its live features."""
    rows = [{"model": m, "layer": layer, **summary(g)}
            for (m, layer), g in feats.groupby(["model", "layer"], sort=False)]
    return pd.DataFrame(rows)


GROUPS = {"ee position": ("ee_x", "ee_y", "ee_z"), "ee velocity": ("ee_vx", "ee_vy", "ee_vz",
                                                                   "ee_speed"),
          "gripper": ("gripper", "gripper_v"), "target distance": ("target_dist",),
          "phase": ("phase",)}  # the state quantities, grouped for `holdings`
STRONG = 0.5  # |r| at which a feature is said to hold a quantity


def holdings(feats: pd.DataFrame, strong: float = STRONG) -> pd.DataFrame:
    """Per model and layer, how many live features hold each group of state quantities, the
    task's identity and an action dimension (|r| >= strong with one of them)."""
    rows = []
    for (m, layer), g in feats[feats.fires > 0].groupby(["model", "layer"], sort=False):
        row = {"model": m, "layer": layer, "live": len(g)}
        for name, cols in GROUPS.items():
            row[name] = int((g[[f"r:{c}" for c in cols]].abs().max(axis=1) >= strong).sum())
        task_cols = [c for c in g.columns if c.startswith("r:task_")]
        row["task"] = int((g[task_cols].abs().max(axis=1) >= strong).sum()) if task_cols else 0
        row["action"] = int((g["r_action"].abs() >= strong).sum())
        rows.append(row)
    return pd.DataFrame(rows)


def report_markdown(folder: str | Path, n: int = 5) -> str:
    recon, feats = tables(folder)
    parts = ["## Reconstruction (held-out episodes)\n", reconstruction_markdown(recon),
             "\n## Generality of the live features\n", markdown_table(generality_table(feats)),
             f"\n## Live features holding a quantity (|r| >= {STRONG})\n",
             markdown_table(holdings(feats))]
    models = list(feats.model.unique())
    pairs = [(a, b) for i, a in enumerate(models) for b in models[i + 1:]]
    if pairs:
        parts += ["\n## Features matched across models (decoder cosine)\n",
                  markdown_table(matching_table(folder, pairs))]
    for model in models:
        parts += [f"\n## {model}: top features by correlation with the state\n",
                  markdown_table(top_features(feats, model, n))]
    return "\n".join(parts)


def candidates(feats: pd.DataFrame, model: str, n: int, layers=None,
               min_effective: float = 5.0) -> pd.DataFrame:
    """The n general features of a model (effective episodes >= min_effective) with the
    strongest correlation to a closed-loop measure in STEERABLE, one per (layer, quantity):
    each with the quantity and the sign steering up should move it."""
    r_cols = [c for c in feats.columns if c.startswith("r:")]
    mine = feats[(feats.model == model) & (feats.fires > 0)
                 & (feats.effective_episodes >= min_effective)]
    if layers:
        mine = mine[mine.layer.isin(list(layers))]
    rows = []
    for q in STEERABLE:
        col = f"r:{q}"
        if col not in r_cols or q not in MEASURES:
            continue
        for _, row in mine.iterrows():
            rows.append({"layer": row.layer, "feature": int(row.feature), "quantity": q,
                         "r": float(row[col]), "typical": float(row.typical),
                         "effective_episodes": float(row.effective_episodes)})
    if not rows:
        raise ConfigError(f"no general feature of {model} to steer")
    table = pd.DataFrame(rows)
    table["abs_r"] = table.r.abs()
    table = table.sort_values("abs_r", ascending=False)
    table = table.drop_duplicates(["layer", "feature"]).drop_duplicates(["quantity"])
    return table.head(n).drop(columns="abs_r").reset_index(drop=True)


def bundled(folder: str | Path, model: str, layer: str) -> bool:
    """Whether the folder holds the dictionary itself, not only its rows in the tables (the
    fixtures leave the keypoints' out: docs/fixtures.md)."""
    return (Path(folder) / model / f"{layer}.safetensors").is_file()


def dictionary(folder: str | Path, model: str, layer: str):
    """A kept dictionary and its meta."""
    path = Path(folder) / model / f"{layer}.safetensors"
    if not path.is_file():
        raise ConfigError(f"{path}: no dictionary for {model} / {layer}")
    return load_sae(path)


def expected_sign(r: float, alpha: float) -> int:
    """The sign steering should move a quantity by (0 where r is NaN: a dead feature)."""
    return int(np.nan_to_num(np.sign(r) * np.sign(alpha)))


# ----------------------------------------------------------------------------- matching
MATCHED = 0.7


def _directions(folder: str | Path, model: str, layer: str, live: set[int]) -> np.ndarray:
    sae, _ = dictionary(folder, model, layer)
    w = sae.w_dec.detach()
    w = w / w.norm(dim=1, keepdim=True).clamp_min(1e-8)
    return w[sorted(live)].numpy()


def best_cosines(folder: str | Path, a: str, b: str, layer: str) -> np.ndarray:
    """Per live feature of `a`, its largest |cosine| with a live feature of `b`."""
    _, feats = tables(folder)
    live = {m: set(feats[(feats.model == m) & (feats.layer == layer) & (feats.fires > 0)]
                   .feature.astype(int)) for m in (a, b)}
    da, db = (_directions(folder, m, layer, live[m]) for m in (a, b))
    return np.abs(da @ db.T).max(1) if len(da) and len(db) else np.array([])


def chance(width: int, n_b: int, n_a: int = 200, seed: int = 0) -> float:
    """The median best |cosine| of n_a random unit directions against n_b others."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(n_a + n_b, width, generator=gen)
    x = x / x.norm(dim=1, keepdim=True)
    return float((x[:n_a] @ x[n_a:].T).abs().max(dim=1).values.median())


def matching_table(folder: str | Path, pairs: list[tuple[str, str]]) -> pd.DataFrame:
    """Per (A, B, layer): A's live features, the share matched in B, the median best cosine
    and what random directions give."""
    _, feats = tables(folder)
    rows = []
    for a, b in pairs:
        for layer in feats[feats.model == a].layer.unique():
            if not ((feats.model == b) & (feats.layer == layer)).any() or not (
                    bundled(folder, a, layer) and bundled(folder, b, layer)):
                continue
            cos = best_cosines(folder, a, b, layer)
            sae, _ = dictionary(folder, b, layer)
            n_b = int(((feats.model == b) & (feats.layer == layer) & (feats.fires > 0)).sum())
            rows.append({"from": a, "to": b, "layer": layer, "live": len(cos),
                         "matched": float((cos >= MATCHED).mean()) if len(cos) else np.nan,
                         "median_cosine": float(np.median(cos)) if len(cos) else np.nan,
                         "chance": chance(sae.cfg.d_in, max(n_b, 1))})
    return pd.DataFrame(rows)
