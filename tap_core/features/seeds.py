"""General against memorised over training seeds: arms (TAP Stage 2, Standard BC, phi-only)
each given as one dictionary folder model per training seed, read from one or more folders
written by `tap features train`, and compared seed by seed.

Per (arm, seed, layer) the generality summary of the kept dictionary's live features
(tap_core.features.describe.summary). An arm is compared against a baseline arm per layer by
the paired difference of a statistic (the median effective episodes, or the memorised share)
over the seeds the two share, paired by position (seed i of one with seed i of the other).
Intervals: per seed, a bootstrap over each dictionary's live features; over seeds, a
hierarchical bootstrap (the seed pairs resampled, then each resampled pair's features), and
the seed-only spread (the seeds' differences resampled). With three seeds the seed-only
bootstrap has 10 distinct resamples: read it with the number of seeds whose difference has
the mean's sign."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from tap_core.errors import ConfigError
from tap_core.features.describe import summary
from tap_core.features.report import tables

STATS = {"median_effective_episodes": ("effective_episodes", np.median),
         "memorised": ("memorised", np.mean)}  # statistic -> (feature column, reducer)


def parse_arm(spec: str) -> tuple[str, list[str]]:
    """`ARM=MODEL[,MODEL...]`: an arm and its models, one per training seed, in seed order."""
    arm, sep, models = spec.partition("=")
    names = [m for m in models.split(",") if m]
    if not sep or not arm or not names or len(set(names)) != len(names):
        raise ConfigError(f"arm {spec!r}: expected ARM=MODEL[,MODEL...], each model once")
    return arm, names


def read_folders(folders: Sequence[str | Path]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The reconstruction and feature tables of several dictionary folders, stacked; a model
    named in two folders is refused (which one would be meant?)."""
    recons, feats, seen = [], [], {}
    for folder in folders:
        recon, feat = tables(folder)
        for model in feat.model.unique():
            if model in seen:
                raise ConfigError(f"model {model!r} is in both {seen[model]} and {folder}")
            seen[model] = folder
        recons.append(recon)
        feats.append(feat)
    if not feats:
        raise ConfigError("name at least one dictionary folder")
    return pd.concat(recons, ignore_index=True), pd.concat(feats, ignore_index=True)


def _check(feats: pd.DataFrame, arms: dict[str, list[str]]) -> None:
    missing = sorted({m for ms in arms.values() for m in ms} - set(feats.model.unique()))
    if missing:
        raise ConfigError(f"no dictionaries of {missing} in the folders named")


def seed_table(feats: pd.DataFrame, arms: dict[str, list[str]]) -> pd.DataFrame:
    """Per (arm, seed, layer): the model and the generality summary of its live features."""
    _check(feats, arms)
    rows = []
    for arm, models in arms.items():
        for seed, model in enumerate(models):
            for layer, g in feats[feats.model == model].groupby("layer", sort=False):
                rows.append({"arm": arm, "seed": seed, "model": model, "layer": layer,
                             **summary(g)})
    return pd.DataFrame(rows)


def _live(feats: pd.DataFrame, model: str, layer: str, column: str) -> np.ndarray:
    g = feats[(feats.model == model) & (feats.layer == layer) & (feats.fires > 0)]
    return g[column].to_numpy(float)


def _boot_stat(x: np.ndarray, reduce, rng: np.random.Generator, n: int) -> np.ndarray:
    """The statistic of n resamples of x (with replacement)."""
    return reduce(x[rng.integers(0, len(x), (n, len(x)))], axis=1)


def _interval(values: np.ndarray) -> tuple[float, float]:
    lo, hi = np.percentile(values, [2.5, 97.5])
    return float(lo), float(hi)


def paired(feats: pd.DataFrame, arm: list[str], baseline: list[str], layer: str,
           stat: str = "median_effective_episodes", boot: int = 2000, seed: int = 0
           ) -> tuple[pd.DataFrame, dict]:
    """Arm minus baseline on one layer: a row per seed pair (each statistic, the difference
    and its 95% interval over the features), and the summary over the pairs (the mean
    difference, its hierarchical and seed-only 95% intervals, the seeds of its sign)."""
    if stat not in STATS:
        raise ConfigError(f"statistic {stat!r}: one of {sorted(STATS)}")
    column, reduce = STATS[stat]
    rng = np.random.default_rng(seed)
    rows, boots = [], []
    for i, (a, b) in enumerate(zip(arm, baseline, strict=False)):
        xa, xb = _live(feats, a, layer, column), _live(feats, b, layer, column)
        if not len(xa) or not len(xb):
            continue
        d = _boot_stat(xa, reduce, rng, boot) - _boot_stat(xb, reduce, rng, boot)
        boots.append(d)
        lo, hi = _interval(d)
        rows.append({"seed": i, "model": a, "baseline": b, "value": float(reduce(xa)),
                     "baseline_value": float(reduce(xb)),
                     "diff": float(reduce(xa) - reduce(xb)), "lo": lo, "hi": hi})
    table = pd.DataFrame(rows)
    if table.empty:
        raise ConfigError(f"{layer}: no seed with live features in both arms")
    diffs = table["diff"].to_numpy()
    n = len(diffs)
    pick = rng.integers(0, n, (boot, n))  # the seed pairs of each resample
    draw = rng.integers(0, boot, (boot, n))  # then a resample of each picked pair's features
    hier = np.stack(boots)[pick, draw].mean(1)
    seed_only = diffs[pick].mean(1)
    mean = float(diffs.mean())
    over = {"layer": layer, "stat": stat, "seeds": n, "mean_diff": mean,
            "hier_lo": _interval(hier)[0], "hier_hi": _interval(hier)[1],
            "seed_lo": _interval(seed_only)[0], "seed_hi": _interval(seed_only)[1],
            "seeds_same_sign": int((np.sign(diffs) == np.sign(mean)).sum()) if mean else 0}
    return table, over


def comparison(feats: pd.DataFrame, arms: dict[str, list[str]], baseline: str,
               stats: Sequence[str] = tuple(STATS), boot: int = 2000, seed: int = 0
               ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Every other arm against the baseline, per layer and statistic: the per-seed rows and
    the summaries over seeds."""
    _check(feats, arms)
    if baseline not in arms:
        raise ConfigError(f"baseline {baseline!r} is not one of the arms {sorted(arms)}")
    per_seed, over = [], []
    layers = feats[feats.model.isin(arms[baseline])].layer.unique()
    for name, models in arms.items():
        if name == baseline:
            continue
        for layer in layers:
            for stat in stats:
                table, summ = paired(feats, models, arms[baseline], layer, stat, boot, seed)
                per_seed.append(table.assign(arm=name, baseline_arm=baseline, layer=layer,
                                             stat=stat))
                over.append({"arm": name, "baseline": baseline, **summ})
    return pd.concat(per_seed, ignore_index=True), pd.DataFrame(over)


def recon_table(recon: pd.DataFrame, arms: dict[str, list[str]]) -> pd.DataFrame:
    """The kept dictionaries' FVE, L0, dead share and recovered action, per arm, seed and
    layer."""
    arm_of = {m: (a, i) for a, ms in arms.items() for i, m in enumerate(ms)}
    kept = recon[recon.kept.astype(bool) & recon.model.isin(list(arm_of))].copy()
    kept.insert(0, "seed", [arm_of[m][1] for m in kept.model])
    kept.insert(0, "arm", [arm_of[m][0] for m in kept.model])
    return kept[["arm", "seed", "model", "layer", "k", "fve", "l0", "dead", "recovered"]]
