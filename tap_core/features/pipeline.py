"""`tap features train`, end to end: the frames of stored episodes, each model's layer rows
on them, a TopK dictionary per (model, layer, k) trained on the training episodes and measured
on the held-out ones (tap_core.features.metrics), and per (model, layer) the kept dictionary
(the smallest k that meets the goal, FVE >= 0.9 at <= 5% dead, else the best FVE) saved with
the description of each of its features (tap_core.features.describe)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from tap_core.errors import ConfigError
from tap_core.features.collect import Activations, collect, encode_frames, held_out
from tap_core.features.data import EpisodeFrames
from tap_core.features.describe import describe, top_frames
from tap_core.features.metrics import COLUMNS, layer_row
from tap_core.features.readers import check_known, load_reader
from tap_core.features.sae import SaeConfig, TopKSAE, save_sae, train_sae

GOAL_FVE, GOAL_L0, GOAL_DEAD = 0.9, 32, 0.05  # issue 44's goal for a dictionary
RECON = "reconstruction.csv"  # every (model, layer, k) trained
FEATURES = "features.csv.gz"  # one row per feature of each kept dictionary
TOP_FRAMES = "top_frames.csv.gz"  # each live feature's most active frames
RUN = "run.json"


@dataclass
class Recipe:
    """What `train` fits: layers, the k swept, dictionary width and training."""

    layers: Sequence[str] = ()  # empty: every layer each model has
    ks: Sequence[int] = (8, 16, 32)
    expansion: int = 4  # features per input dimension
    steps: int = 2000
    batch_topk: bool = False
    held_out: float = 0.2  # share of episodes held out for the measures
    max_rows: int = 60_000  # training rows per layer (positions drawn for a spatial layer)
    seed: int = 0
    extra: dict = field(default_factory=dict)  # recorded in run.json


def training_rows(acts: Activations, layer: str, train: np.ndarray, max_rows: int,
                  seed: int) -> np.ndarray:
    """The training episodes' rows of a layer, at most `max_rows` drawn with `seed`."""
    x = acts.layers[layer][train]
    x = x.reshape(-1, x.shape[-1]).astype(np.float32)
    if len(x) > max_rows:
        x = x[np.random.default_rng(seed).choice(len(x), max_rows, replace=False)]
    return x


def meets_goal(row: dict) -> bool:
    return row["fve"] >= GOAL_FVE and row["l0"] <= GOAL_L0 and row["dead"] <= GOAL_DEAD


def keep(rows: list[dict]) -> int:
    """Which of one (model, layer)'s rows to keep: the smallest k meeting the goal, else the
    best FVE at L0 <= 32."""
    good = [i for i, r in enumerate(rows) if meets_goal(r)]
    if good:
        return min(good, key=lambda i: rows[i]["k"])
    within = [i for i, r in enumerate(rows) if r["l0"] <= GOAL_L0] or list(range(len(rows)))
    return max(within, key=lambda i: rows[i]["fve"])


def model_layers(reader, recipe: Recipe, name: str) -> list[str]:
    """The recipe's layers that a model has (all of its own when the recipe names none)."""
    if not recipe.layers:
        return list(reader.layers)
    mine = [layer for layer in recipe.layers if layer in reader.layers]
    if not mine:
        raise ConfigError(f"{name} has none of the layers {', '.join(recipe.layers)}; its "
                          f"layers: {', '.join(reader.layers)}")
    return mine


def fit_layer(reader, acts: Activations, layer: str, episodes: Sequence[EpisodeFrames],
              recipe: Recipe, test: np.ndarray, progress: bool
              ) -> tuple[list[dict], list[TopKSAE], list[np.ndarray]]:
    """One dictionary per k of the recipe on one layer, each measured, with its per-frame
    codes of every frame."""
    x = training_rows(acts, layer, ~test, recipe.max_rows, recipe.seed)
    rows, saes, codes = [], [], []
    for k in recipe.ks:
        cfg = SaeConfig(x.shape[1], recipe.expansion * x.shape[1], k, recipe.batch_topk,
                        steps=recipe.steps, seed=recipe.seed)
        sae, losses = train_sae(x, cfg, progress, f"{acts.model} {layer} k={k}")
        codes.append(encode_frames(sae, acts.layers[layer]))
        row = layer_row(reader, acts, layer, sae, test, episodes, codes[-1])
        row["loss_first"], row["loss_last"] = losses[0], losses[-1]
        rows.append(row)
        saes.append(sae)
    return rows, saes, codes


def train_models(models: dict[str, str], episodes: Sequence[EpisodeFrames], out: Path,
                 recipe: Recipe, progress: bool = True) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Train, measure and keep the dictionaries of each model (name -> a native checkpoint
    path or a policy spec: `qwen_fast:`, `remote:`, tap_core.features.readers); writes
    `<out>/<model>/<layer>.safetensors|json`, RECON, FEATURES and RUN."""
    for layer in recipe.layers:
        check_known(layer)
    if not models:
        raise ConfigError("name at least one model to learn dictionaries of")
    out.mkdir(parents=True, exist_ok=True)
    recon, described, tops, learned = [], [], [], {}
    for name, path in models.items():
        reader = load_reader(path)
        layers = learned[name] = model_layers(reader, recipe, name)
        acts = collect(reader, name, episodes, progress)
        test = held_out(acts.frames, recipe.held_out, recipe.seed)
        for layer in layers:
            rows, saes, codes = fit_layer(reader, acts, layer, episodes, recipe, test, progress)
            best = keep(rows)
            for i, row in enumerate(rows):
                row["kept"] = i == best
            recon += rows
            save_sae(saes[best], out / name / layer,
                     {"model": name, "checkpoint": str(path), "layer": layer, **rows[best]})
            z = codes[best]
            for table, into in ((describe(z, acts.frames), described),
                                (top_frames(z, acts.frames), tops)):
                table.insert(0, "layer", layer)
                table.insert(0, "model", name)
                into.append(table)
        recon_df, feats = write_tables(out, recon, described, tops)  # after each model
    run = {"models": models, "layers": learned, "episodes": len(episodes),
           "frames": int(sum(e.num_steps for e in episodes)),
           "sources": sorted({e.source for e in episodes}), "torch": torch.__version__,
           "recipe": {k: (list(v) if isinstance(v, tuple) else v)
                      for k, v in recipe.__dict__.items()}}
    (out / RUN).write_text(json.dumps(run, indent=1, default=str))
    return recon_df, feats


def write_tables(out: Path, recon: list[dict], described: list[pd.DataFrame],
                 tops: list[pd.DataFrame]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """RECON, FEATURES and TOP_FRAMES of what is trained so far."""
    recon_df = pd.DataFrame(recon)[[*COLUMNS, "loss_first", "loss_last", "kept"]]
    feats = pd.concat(described, ignore_index=True)
    recon_df.to_csv(out / RECON, index=False, float_format="%.4g")
    feats.to_csv(out / FEATURES, index=False, float_format="%.3g")
    pd.concat(tops, ignore_index=True).to_csv(out / TOP_FRAMES, index=False,
                                              float_format="%.3g")
    return recon_df, feats
