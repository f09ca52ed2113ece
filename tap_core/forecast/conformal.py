"""Functional conformal thresholds (SAFE's time-varying band, after Diquigiovanni et al.):
threshold(t) = mu(t) + h * sigma(t), with mu and sigma the mean and spread of successful
rollouts' score curves (the modulation, from the detector's own training successes) and h the
conformal quantile of max_t (s(t) - mu(t)) / sigma(t) over held-out successful rollouts. A new
success from the same distribution crosses the band anywhere with probability at most alpha."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tap_core.errors import AnalysisError

ALPHAS = (0.05, 0.1)
SIGMA_FLOOR = 1e-6  # relative to the spread's median: a constant score curve still divides


@dataclass
class Band:
    """A time-varying alarm threshold: mu(t) + h * sigma(t), t = 0 .. len(mu)-1 (the last value
    holds beyond), at level alpha from `n_cal` calibration curves."""

    mu: np.ndarray
    sigma: np.ndarray
    h: float  # inf when n_cal is too small for alpha: the band never alarms
    alpha: float
    n_cal: int

    def threshold(self, length: int) -> np.ndarray:
        """The threshold at steps 0 .. length-1."""
        idx = np.minimum(np.arange(length), len(self.mu) - 1)
        return self.mu[idx] + self.h * self.sigma[idx]


def _stack(curves: Sequence[np.ndarray]) -> np.ndarray:
    """Curves of varying length as a (N, T_max) array padded with NaN."""
    longest = max(len(c) for c in curves)
    out = np.full((len(curves), longest), np.nan)
    for i, c in enumerate(curves):
        out[i, : len(c)] = c
    return out


def modulation(curves: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """mu(t) and sigma(t) of score curves (each step over the curves that reach it)."""
    if not len(curves):
        raise AnalysisError("a conformal band needs successful rollouts to centre on")
    stack = _stack(curves)
    mu = np.nanmean(stack, axis=0)
    sigma = np.nan_to_num(np.nanstd(stack, axis=0))
    floor = max(float(np.median(sigma)), 1.0) * SIGMA_FLOOR
    return mu, np.maximum(sigma, floor)


def conformal_quantile(values: Sequence[float], alpha: float) -> float:
    """The ceil((n + 1)(1 - alpha))-th smallest value: inf when that exceeds n."""
    v = np.sort(np.asarray(values, float))
    k = math.ceil((len(v) + 1) * (1 - alpha))
    return float(v[k - 1]) if 1 <= k <= len(v) else float("inf")


def fit_band(train_curves: Sequence[np.ndarray], cal_curves: Sequence[np.ndarray],
             alpha: float, cutoff: int | None = None) -> Band:
    """The band at level alpha: modulated by the training successes' curves, its width from
    the calibration successes' curves (each read up to `cutoff`, SAFE's horizon)."""
    if not 0 < alpha < 1:
        raise AnalysisError(f"alpha must be in (0, 1), got {alpha}")
    mu, sigma = modulation(train_curves)
    scores = []
    for c in cal_curves:
        c = np.asarray(c, float)[: cutoff or len(c)]
        idx = np.minimum(np.arange(len(c)), len(mu) - 1)
        scores.append(float(np.max((c - mu[idx]) / sigma[idx])))
    return Band(mu, sigma, conformal_quantile(scores, alpha), alpha, len(scores))
