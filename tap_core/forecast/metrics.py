"""SAFE's protocol for failure detectors (`failure_prob/utils/metrics.py` in vla-safe/SAFE),
written for this workbench: an episode's score is the maximum of its step scores up to the
task's shortest successful episode (or its end); ROC-AUC and PR-AUC over episodes; at a
conformal threshold, TPR, TNR, balanced accuracy and the normalized detection time (first
alarm step / episode length, 1.0 when missed). Added here: the lead time before a failure's
onset (steps, and seconds at CONTROL_HZ) and the false-alarm rate on held-out successes with
its Clopper-Pearson interval, to set against alpha."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.stats import beta, rankdata

from tap_core.constants import CONTROL_HZ


def episode_score(step_scores: np.ndarray, cutoff: int | None = None) -> float:
    """The max of the step scores over the first `cutoff` steps (all when None or longer)."""
    s = np.asarray(step_scores, float)
    n = len(s) if cutoff is None else max(1, min(int(cutoff), len(s)))
    return float(np.max(s[:n]))


def first_alarm(step_scores: np.ndarray, threshold: np.ndarray,
                cutoff: int | None = None) -> int | None:
    """The first step whose score exceeds the (time-varying) threshold, within `cutoff`."""
    s = np.asarray(step_scores, float)
    n = len(s) if cutoff is None else max(1, min(int(cutoff), len(s)))
    above = np.flatnonzero(s[:n] > np.asarray(threshold, float)[:n])
    return int(above[0]) if len(above) else None


def detection_time(alarm: int | None, length: int) -> float:
    """First alarm step / episode length; 1.0 when no alarm fired (SAFE's convention)."""
    return 1.0 if alarm is None else float(alarm) / float(length)


def lead_steps(alarm: int | None, onset: int | None) -> float:
    """Steps from the first alarm to the failure's onset (negative: the alarm came after it);
    NaN without an alarm or an onset."""
    if alarm is None or onset is None or (isinstance(onset, float) and np.isnan(onset)):
        return float("nan")
    return float(onset) - float(alarm)


def lead_seconds(steps: float, hz: float = CONTROL_HZ) -> float:
    """A lead in steps as seconds at the control rate."""
    return float(steps) / hz


def roc_auc(labels: Sequence, scores: Sequence) -> float:
    """P(score of a positive > score of a negative), ties counting one half (Mann-Whitney);
    NaN unless both classes are present."""
    y, s = np.asarray(labels, bool), np.asarray(scores, float)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if not n_pos or not n_neg:
        return float("nan")
    u = rankdata(s)[y].sum() - n_pos * (n_pos + 1) / 2  # average ranks over ties
    return float(u / (n_pos * n_neg))


def pr_auc(labels: Sequence, scores: Sequence) -> float:
    """Average precision: sum over thresholds of (recall gained) x precision; NaN without
    positives."""
    y, s = np.asarray(labels, bool), np.asarray(scores, float)
    if not y.any():
        return float("nan")
    ap, tp_prev = 0.0, 0
    for value in np.unique(s)[::-1]:
        chosen = s >= value
        tp = int((chosen & y).sum())
        ap += (tp - tp_prev) / y.sum() * tp / chosen.sum()
        tp_prev = tp
    return float(ap)


def bootstrap_auc(labels: Sequence, scores: Sequence, n_boot: int = 1000,
                  seed: int = 0) -> tuple[float, float]:
    """The 2.5 / 97.5 percentiles of ROC-AUC over resamples of the episodes, failures and
    successes resampled apart (their counts kept): `seed_auc` of one seed."""
    _, lo, hi, _ = seed_auc([(labels, scores, None)], n_boot, seed)
    return lo, hi


def seed_auc(groups: Sequence[tuple[Sequence, Sequence, Sequence | None]], n_boot: int = 1000,
             seed: int = 0) -> tuple[float, float, float, list[float]]:
    """Over training seeds, the mean ROC-AUC (or, where a group carries a second detector's
    scores on the same episodes, the mean paired difference AUC(a) - AUC(b)) with its
    two-stage percentile interval: each replicate draws as many seeds as there are, with
    replacement, and resamples each drawn seed's failures and successes apart (the same
    episodes for both detectors). Returns the mean, the 2.5 / 97.5 percentiles and the
    per-seed values; one seed gives the ordinary bootstrap over its episodes."""
    prepared = []
    for labels, a, b in groups:
        y = np.asarray(labels, bool)
        prepared.append((y, np.asarray(a, float), None if b is None else np.asarray(b, float),
                         np.flatnonzero(y), np.flatnonzero(~y)))

    def stat(y, a, b, idx):
        value = roc_auc(y[idx], a[idx])
        return value if b is None else value - roc_auc(y[idx], b[idx])

    per_seed = [stat(y, a, b, np.arange(len(y))) for y, a, b, _, _ in prepared]
    usable = [p for p, v in zip(prepared, per_seed, strict=True) if np.isfinite(v)]
    if not usable or n_boot < 1:
        nan = float("nan")
        return nan, nan, nan, per_seed
    rng = np.random.default_rng(seed)
    k = len(usable)
    reps = np.empty(n_boot)
    for r in range(n_boot):
        drawn = rng.integers(0, k, k) if k > 1 else [0]
        values = []
        for j in drawn:
            y, a, b, pos, neg = usable[j]
            idx = np.concatenate([rng.choice(pos, len(pos)), rng.choice(neg, len(neg))])
            values.append(stat(y, a, b, idx))
        reps[r] = np.mean(values)
    lo, hi = np.percentile(reps, [2.5, 97.5])
    return float(np.nanmean(per_seed)), float(lo), float(hi), per_seed


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The exact binomial interval of a rate k / n."""
    if n <= 0:
        return float("nan"), float("nan")
    a = (1 - level) / 2
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a, k + 1, n - k))
    return lo, hi


def alarm_rates(failed: Sequence, alarmed: Sequence) -> dict[str, float]:
    """TPR (failures that alarmed), TNR (successes that did not) and their mean."""
    y, a = np.asarray(failed, bool), np.asarray(alarmed, bool)
    tpr = float(a[y].mean()) if y.any() else float("nan")
    tnr = float((~a[~y]).mean()) if (~y).any() else float("nan")
    return {"tpr": tpr, "tnr": tnr, "balanced_accuracy": (tpr + tnr) / 2}


def false_alarms(alarmed_successes: Sequence, alpha: float) -> dict[str, float]:
    """The false-alarm rate on held-out successes, its 95% Clopper-Pearson interval and
    whether alpha lies at or above its lower end (the guarantee is FAR <= alpha)."""
    a = np.asarray(alarmed_successes, bool)
    k, n = int(a.sum()), len(a)
    lo, hi = clopper_pearson(k, n)
    return {"far": k / n if n else float("nan"), "far_lo": lo, "far_hi": hi, "n_success": n,
            "far_within_alpha": bool(n and lo <= alpha)}
