"""The forecast's protocol: per arm (each policy has its own features) and per fold, fit a
detector on the training episodes, a functional conformal band per alpha on its training and
calibration successes, and score the held-out episodes; one row per (split, detector, episode)
with the episode's score (SAFE: the max of its step scores up to the task's shortest successful
episode) and its first alarm at each alpha, plus each held-out episode's score curve and
thresholds for a replay to show."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from tqdm import tqdm

from tap_core.errors import AnalysisError
from tap_core.forecast.conformal import ALPHAS, fit_band
from tap_core.forecast.detectors import make_detector
from tap_core.forecast.metrics import episode_score, first_alarm
from tap_core.forecast.splits import Fold, make_folds

if TYPE_CHECKING:
    from tap_core.forecast.features import EpisodeFeatures

DEFAULT_DETECTORS = ("mlp", "lstm", "mahalanobis", "knn", "stac", "elapsed_time")
NEEDS_SPREAD = frozenset({"stac"})  # detectors that read the action spread under noise


def alarm_column(alpha: float) -> str:
    """The table column of the first alarm step at level alpha."""
    return f"alarm_{alpha:g}"


def cutoffs(episodes: Sequence[EpisodeFeatures]) -> dict[str, int]:
    """Per task, the length of its shortest successful episode (SAFE's horizon); tasks
    without a success are absent (their episodes are read to the end)."""
    out: dict[str, int] = {}
    for e in episodes:
        if e.success:
            out[e.task] = min(out.get(e.task, e.num_steps), e.num_steps)
    return out


def run_fold(episodes: Sequence[EpisodeFeatures], fold: Fold, detector: str, seed: int,
             horizon: dict[str, int], alphas: Sequence[float] = ALPHAS,
             fitted: dict | None = None) -> tuple[list[dict], dict[str, np.ndarray]]:
    """One detector on one fold: the test rows and their curves (score, then a threshold per
    alpha, as columns). `fitted` keeps the last detector fitted, by its training episodes, so
    consecutive folds that share them (unseen_scenario's) fit one."""
    key = (detector, tuple(episodes[i].uid for i in fold.train))
    det = (fitted or {}).get(key)
    if det is None:
        det = make_detector(detector, seed).fit([episodes[i] for i in fold.train])
        if fitted is not None:
            fitted.clear()
            fitted[key] = det
    train_ok = [det.score(episodes[i]) for i in fold.train if episodes[i].success]
    cal = [det.score(episodes[i])[: horizon.get(episodes[i].task)] for i in fold.cal]
    bands = {a: fit_band(train_ok, cal, a) for a in alphas}
    rows, curves = [], {}
    for i in fold.test:
        e = episodes[i]
        s = det.score(e)
        cut = horizon.get(e.task, e.num_steps)
        row = {"fold": fold.name, "detector": detector, "uid": e.uid, "episode_id": e.episode_id,
               "model": e.model, "task": e.task, "scenario": e.scenario,
               "success": e.success, "length": e.num_steps, "cutoff": cut,
               "score": episode_score(s, cut), "n_train": len(fold.train),
               "n_cal": len(fold.cal)}
        thresholds = []
        for a, band in bands.items():
            thr = band.threshold(len(s))
            thresholds.append(thr)
            row[alarm_column(a)] = first_alarm(s, thr, cut)
            row[f"h_{a:g}"] = band.h
        rows.append(row)
        curves[f"{detector}/{e.uid}"] = np.stack([s, *thresholds], axis=1).astype(np.float32)
    return rows, curves


def evaluate(episodes: Sequence[EpisodeFeatures], split: str,
             detectors: Sequence[str] = DEFAULT_DETECTORS, seed: int = 0,
             alphas: Sequence[float] = ALPHAS, progress: bool = True,
             notes: list[str] | None = None) -> tuple[pd.DataFrame, dict[str, np.ndarray]]:
    """Every detector on every fold of `split`, each arm (model) apart: the per-episode table
    (with `split` and `seed` columns) and the curves keyed `<split>/<detector>/<uid>`. An arm
    the split cannot fold (one task, no perturbed scenario), and a fold a detector cannot fit
    (no success, or no failure, to learn from), are left out and said so in `notes`."""
    arms = sorted({e.model for e in episodes})
    horizon = cutoffs(episodes)
    work = []
    for arm in arms:
        mine = [e for e in episodes if e.model == arm]
        try:
            folds = make_folds(split, mine, seed)
        except AnalysisError as err:
            if notes is not None:
                notes.append(f"{split} {arm}: left out ({err})")
            continue
        work += [(mine, fold, d) for d in detectors for fold in folds]
    rows, curves, fitted = [], {}, {}
    for mine, fold, d in tqdm(work, desc=f"forecast {split}", unit="fold", disable=not progress):
        try:
            r, c = run_fold(mine, fold, d, seed, horizon, alphas, fitted)
        except AnalysisError as err:
            if notes is not None:
                notes.append(f"{split} {mine[0].model} {fold.name} {d}: left out ({err})")
            continue
        rows += r
        curves |= {f"{split}/{k}": v for k, v in c.items()}
    table = pd.DataFrame(rows, columns=None if rows else ["detector", "model", "episode_id"])
    table.insert(0, "split", split)
    table.insert(1, "seed", seed)
    return table, curves


def with_labels(table: pd.DataFrame, labels: pd.DataFrame) -> pd.DataFrame:
    """The table joined with each episode's category, subtype and onset (forecast.labels)."""
    return table.merge(labels, on="episode_id", how="left")
