"""Statistics across training seeds: a success rate's across-seed mean with a hierarchical
bootstrap interval, and McNemar's paired test of two arms on the same test episodes.

One training run is not evidence here: two Standard BC runs that differed only in float
rounding differed by 10-15 points. So an arm is trained once per training seed, and

- `hierarchical_bootstrap` resamples the training seeds, then the trials within each
  resampled seed: its interval holds both the run-to-run spread and the trial noise (a
  Wilson interval over one run's trials holds only the latter);
- `mcnemar` compares two arms on the episodes both ran (every model meets identical initial
  states, so trial i of a task and scenario is the same episode for both): only the
  discordant pairs (one arm succeeded, the other failed) carry evidence. Per training seed the
  arms are paired by seed (TAP's seed s with BC's seed s, each evaluated on the same test
  episodes); pooled, the discordant counts of all seeds are summed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

EPISODE_KEYS = ("task", "scenario", "seed", "trial")  # what names one test episode
TRAIN_SEED = "train_seed"  # the column naming a row's training seed (tables.with_train_seeds)
EXACT_BELOW = 25  # McNemar is exact (binomial on the discordant pairs) below this many


@dataclass(frozen=True)
class SeedInterval:
    """An across-seed mean success rate (fractions in [0, 1]) with its bootstrap interval."""

    mean: float  # the mean over training seeds of each seed's rate
    low: float
    high: float
    per_seed: dict[Any, float] = field(default_factory=dict)  # training seed -> its rate
    trials: int = 0  # rows over all seeds

    @property
    def n_seeds(self) -> int:
        return len(self.per_seed)


def _order(key: Any) -> tuple:
    """Seeds in order: numbers by value, then any other label (an untagged run) by name."""
    return (0, key, "") if isinstance(key, (int, np.integer)) else (1, 0, str(key))


def _by_seed(df: pd.DataFrame, seed: str | None) -> dict[Any, pd.DataFrame]:
    """training seed -> its rows, seeds in `_order`; no `seed` column: one seed, None."""
    if not seed or seed not in df:
        return {None: df} if len(df) else {}
    groups = dict(list(df.groupby(seed, sort=False)))
    return {k: groups[k] for k in sorted(groups, key=_order)}


def _cells(df: pd.DataFrame, value: str, seed: str | None,
           strata: Sequence[str]) -> dict[Any, list[np.ndarray]]:
    """training seed -> the values of each of its strata (one array per stratum present)."""
    df = df[df[value].notna()]
    out = {}
    for key, part in _by_seed(df, seed).items():
        if strata:
            out[key] = [g[value].to_numpy(float) for _, g in part.groupby(list(strata),
                                                                          sort=True)]
        else:
            out[key] = [part[value].to_numpy(float)]
    return out


def hierarchical_bootstrap(df: pd.DataFrame, value: str = "success", seed: str = TRAIN_SEED,
                           strata: Sequence[str] = (), n_boot: int = 2000,
                           level: float = 0.95, rng: int = 0) -> SeedInterval:
    """The across-seed mean of `value` with a two-stage percentile bootstrap interval.

    A seed's rate is the mean of `value` over its rows, or with `strata` (e.g. ("scenario",)
    for the five-scenario average, ("task",) for SIMPLER's Avg) the mean over its strata of
    each stratum's mean. The estimate is the mean of the seeds' rates. Each of `n_boot`
    replicates draws as many seeds as there are, with replacement, and for every drawn seed
    (each draw anew) resamples the trials of each of its strata with replacement. With one
    seed (or no `seed` column) this is the ordinary bootstrap over trials. Vectorised;
    `rng` seeds a numpy Generator, so the interval is reproducible."""
    cells = _cells(df, value, seed, strata)
    if not cells:
        nan = float("nan")
        return SeedInterval(nan, nan, nan, {}, 0)
    keys = list(cells)
    per_seed = {k: float(np.mean([v.mean() for v in cells[k]])) for k in keys}
    gen = np.random.default_rng(rng)
    k = len(keys)
    # which seed fills each of the k slots of each replicate (one seed: always it)
    drawn = np.zeros((n_boot, k), int) if k == 1 else gen.integers(0, k, size=(n_boot, k))
    stat = np.zeros((n_boot, k))
    for i, key in enumerate(keys):
        mask = drawn == i
        m = int(mask.sum())
        if not m:
            continue
        for values in cells[key]:
            n = len(values)
            stat[mask] += values[gen.integers(0, n, size=(m, n))].mean(axis=1) / len(cells[key])
    low, high = np.quantile(stat.mean(axis=1), [(1 - level) / 2, 1 - (1 - level) / 2])
    return SeedInterval(float(np.mean(list(per_seed.values()))), float(low), float(high),
                        per_seed, int(sum(len(v) for c in cells.values() for v in c)))


@dataclass(frozen=True)
class McNemar:
    """McNemar's test of arms a and b on paired episodes."""

    pairs: int  # episodes both arms ran
    a_only: int  # a succeeded where b failed
    b_only: int  # b succeeded where a failed
    pvalue: float  # two-sided
    exact: bool  # binomial on the discordant pairs (else chi-square, continuity-corrected)

    @property
    def discordant(self) -> int:
        return self.a_only + self.b_only


def mcnemar_counts(a_only: int, b_only: int, pairs: int) -> McNemar:
    """The test from the discordant counts: exact below EXACT_BELOW discordant pairs (what
    `statsmodels.stats.contingency_tables.mcnemar` computes; the concordant cells do not
    enter the statistic)."""
    from statsmodels.stats.contingency_tables import mcnemar as sm_mcnemar  # heavy: statsmodels

    exact = a_only + b_only < EXACT_BELOW
    result = sm_mcnemar([[0, a_only], [b_only, 0]], exact=exact, correction=True)
    return McNemar(int(pairs), int(a_only), int(b_only), float(min(1.0, result.pvalue)), exact)


def mcnemar_pairs(a: Sequence[bool] | np.ndarray, b: Sequence[bool] | np.ndarray) -> McNemar:
    """The test of two outcome arrays already paired position by position."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"paired outcomes must have one shape, got {a.shape} and {b.shape}")
    return mcnemar_counts(int((a & ~b).sum()), int((~a & b).sum()), a.size)


@dataclass(frozen=True)
class PairedTest:
    """McNemar per training seed (the seeds both arms hold) and pooled over them."""

    per_seed: dict[Any, McNemar]
    pooled: McNemar


def mcnemar(a: pd.DataFrame, b: pd.DataFrame, value: str = "success",
            keys: Sequence[str] = EPISODE_KEYS, seed: str = TRAIN_SEED) -> PairedTest:
    """Arms a and b (their rows) paired on the same test episodes (`keys`), per training seed
    and pooled. A training seed is paired with the same seed of the other arm; frames without
    a `seed` column are one seed (keyed None). Episodes only one arm ran are left out. Pooled:
    the discordant counts of every seed summed, then one test."""
    sa, sb = _by_seed(a, seed), _by_seed(b, seed)
    per_seed = {}
    for key in [k for k in sa if k in sb]:
        cols = [*keys, value]
        left = sa[key][cols].dropna().drop_duplicates(list(keys))
        right = sb[key][cols].dropna().drop_duplicates(list(keys))
        both = left.merge(right, on=list(keys), suffixes=("_a", "_b"))
        per_seed[key] = mcnemar_pairs(both[f"{value}_a"].astype(bool),
                                      both[f"{value}_b"].astype(bool))
    pooled = mcnemar_counts(sum(t.a_only for t in per_seed.values()),
                            sum(t.b_only for t in per_seed.values()),
                            sum(t.pairs for t in per_seed.values()))
    return PairedTest(per_seed, pooled)
