"""SAFE's protocol against values computed by hand, and conformal bands that keep their
false-alarm rate on synthetic successes."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tap_core.forecast.conformal import conformal_quantile, fit_band
from tap_core.forecast.metrics import (
    alarm_rates,
    bootstrap_auc,
    clopper_pearson,
    detection_time,
    episode_score,
    false_alarms,
    first_alarm,
    lead_seconds,
    lead_steps,
    pr_auc,
    roc_auc,
    seed_auc,
)
from tap_core.forecast.tables import seed_markdown, seed_table


def test_roc_auc_of_a_known_ordering():
    # failures 0.9 and 0.4 against successes 0.5 and 0.1: 3 of the 4 pairs ordered right
    assert roc_auc([1, 1, 0, 0], [0.9, 0.4, 0.5, 0.1]) == pytest.approx(0.75)
    assert roc_auc([1, 1, 0, 0], [0.9, 0.8, 0.2, 0.1]) == 1.0
    assert roc_auc([1, 1, 0, 0], [0.1, 0.2, 0.8, 0.9]) == 0.0
    assert roc_auc([1, 0], [0.5, 0.5]) == 0.5  # a tie counts one half
    assert np.isnan(roc_auc([1, 1], [0.3, 0.4]))  # one class only


def test_pr_auc_by_hand():
    # ranked 0.9 (fail), 0.8 (ok), 0.7 (fail): precision 1 at recall 1/2, 2/3 at recall 1
    assert pr_auc([1, 0, 1], [0.9, 0.8, 0.7]) == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    assert pr_auc([1, 1, 0], [0.9, 0.8, 0.1]) == pytest.approx(1.0)


def test_episode_score_reads_up_to_the_cutoff():
    s = np.array([0.1, 0.3, 0.2, 0.9])
    assert episode_score(s) == 0.9
    assert episode_score(s, cutoff=3) == 0.3
    assert episode_score(s, cutoff=99) == 0.9


def test_first_alarm_detection_time_and_lead_time():
    s = np.array([0.1, 0.2, 0.6, 0.3, 0.9, 0.95])
    thr = np.array([0.5, 0.5, 0.7, 0.7, 0.8, 0.8])  # time-varying: step 2 stays under it
    assert first_alarm(s, thr) == 4
    assert first_alarm(s, thr, cutoff=4) is None
    assert detection_time(15, 60) == 0.25
    assert detection_time(None, 60) == 1.0  # missed
    assert lead_steps(20, 30) == 10  # alarm at step 20, onset at 30
    assert lead_seconds(lead_steps(20, 30)) == 2.0  # 5 Hz
    assert lead_steps(35, 30) == -5  # after the onset
    assert np.isnan(lead_steps(None, 30)) and np.isnan(lead_steps(20, None))


def test_rates_and_binomial_interval():
    r = alarm_rates([1, 1, 1, 1, 0, 0], [1, 1, 1, 0, 1, 0])
    assert (r["tpr"], r["tnr"], r["balanced_accuracy"]) == (0.75, 0.5, 0.625)
    lo, hi = clopper_pearson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 10))
    lo, hi = clopper_pearson(5, 10)
    assert lo == pytest.approx(0.187, abs=1e-3) and hi == pytest.approx(0.813, abs=1e-3)
    far = false_alarms([True] * 3 + [False] * 97, alpha=0.05)
    assert far["far"] == 0.03 and far["far_within_alpha"]
    assert not false_alarms([True] * 30 + [False] * 70, alpha=0.05)["far_within_alpha"]


def test_bootstrap_interval_holds_the_auc():
    rng = np.random.default_rng(0)
    y = np.r_[np.ones(40), np.zeros(40)]
    s = np.r_[rng.normal(1, 1, 40), rng.normal(0, 1, 40)]
    lo, hi = bootstrap_auc(y, s, n_boot=300, seed=1)
    assert lo < roc_auc(y, s) < hi and 0.5 < lo


def _scored(rng, shift, n=40):
    y = np.r_[np.ones(n, bool), np.zeros(n, bool)]
    return y, np.r_[rng.normal(shift, 1, n), rng.normal(0, 1, n)]


def test_seed_auc_means_the_seeds_and_pairs_their_episodes():
    rng = np.random.default_rng(0)
    groups = [_scored(rng, shift) for shift in (1.0, 1.5, 2.0)]
    mean, lo, hi, per_seed = seed_auc([(y, s, None) for y, s in groups], n_boot=300)
    assert per_seed == [roc_auc(y, s) for y, s in groups]
    assert mean == pytest.approx(np.mean(per_seed)) and lo < mean < hi
    # one seed: the ordinary bootstrap over its episodes, draw for draw
    one = seed_auc([(*groups[1], None)], n_boot=300, seed=0)
    assert one[0] == per_seed[1] and (one[1], one[2]) == bootstrap_auc(*groups[1], 300, 0)
    # a detector against itself differs by exactly nothing on every resample
    assert seed_auc([(y, s, s) for y, s in groups], n_boot=50)[:3] == (0.0, 0.0, 0.0)
    # against a worse detector on the same episodes the difference is positive throughout
    worse = [(y, s, s + rng.normal(0, 10, len(s))) for y, s in groups]
    d, d_lo, _, _ = seed_auc(worse, n_boot=300)
    assert d > 0 and d_lo > 0
    assert np.isnan(seed_auc([(np.ones(3, bool), np.ones(3), None)])[0])  # one class only


def test_seed_table_pools_an_arm_over_its_training_seeds():
    rng = np.random.default_rng(1)
    rows = []
    for model, shift in (("arm", 1.0), ("arm@seed1", 1.5), ("arm@seed2", 2.0)):
        y, s = _scored(rng, shift, 20)
        for det, scores in (("probe", s), ("elapsed_time", np.zeros(len(s)))):
            for i, (fail, score) in enumerate(zip(y, scores, strict=True)):
                rows.append({"split": "unseen_task", "detector": det, "model": model,
                             "uid": f"{model}-{i}", "success": not fail, "score": score,
                             "category": "execution" if fail else "success",
                             "onset": 10.0 if fail else np.nan, "task": "t", "length": 60,
                             "alarm_0.05": 5.0 if fail and i % 2 else np.nan,
                             "alarm_0.1": 5.0 if fail or i == 39 else np.nan})
    over = seed_table(pd.DataFrame(rows), n_boot=100)
    probe = over[(over.detector == "probe") & (over.category == "all")].iloc[0]
    assert probe["model"] == "arm" and probe["seeds"] == 3
    assert (probe["n_failure"], probe["n_success"]) == (60, 60)
    assert probe["delta"] == pytest.approx(probe["roc_auc"] - 0.5) and probe["versus"] == \
        "elapsed_time"
    assert probe["tpr@0.05"] == 0.5 and probe["tpr@0.1"] == 1.0
    assert probe["far@0.1"] == pytest.approx(3 / 60) and probe["far@0.05"] == 0.0
    assert probe["lead_s@0.1"] == pytest.approx(1.0) and probe["n_lead@0.1"] == 60
    assert len(probe["per_seed"].split(" / ")) == 3
    floor = over[over.detector == "elapsed_time"].iloc[0]
    assert floor["roc_auc"] == 0.5 and pd.isna(floor.get("versus"))
    text = seed_markdown(over)
    assert "| probe | arm | all | 3 | 60 / 60 |" in text and "vs elapsed_time" in text


def test_conformal_quantile_is_infinite_with_too_few_successes():
    assert conformal_quantile(np.arange(10.0), 0.05) == float("inf")  # needs 19
    assert conformal_quantile(np.arange(19.0), 0.05) == 18.0
    assert conformal_quantile(np.arange(9.0), 0.1) == 8.0


def _successes(rng: np.random.Generator, n: int, steps: int = 60) -> list[np.ndarray]:
    """Score curves that rise and spread over time, with correlated noise."""
    t = np.arange(steps) / steps
    walk = np.cumsum(rng.normal(0, 0.1, (n, steps)), axis=1)
    return list(t + (0.2 + t) * rng.normal(0, 1, (n, 1)) * 0.5 + walk)


@pytest.mark.parametrize("alpha", [0.05, 0.1])
def test_functional_band_keeps_its_false_alarm_rate(alpha):
    """Each new success meets a band calibrated on its own 199 successes (with 199 the
    conformal rank makes the rate exactly alpha), so the alarms are Bernoulli(alpha) draws:
    the binomial interval of their rate holds alpha."""
    rng = np.random.default_rng(7)
    modulation = _successes(rng, 100)
    alarmed = []
    for _ in range(1500):
        band = fit_band(modulation, _successes(rng, 199), alpha)
        assert band.n_cal == 199 and np.isfinite(band.h)
        alarmed.append(first_alarm(_successes(rng, 1)[0], band.threshold(60)) is not None)
    far = false_alarms(alarmed, alpha)
    assert far["far_lo"] <= alpha <= far["far_hi"], far


def test_a_band_too_narrow_fails_the_check():
    """The same check refuses a band whose width came from the wrong quantile (the median)."""
    rng = np.random.default_rng(7)
    band = fit_band(_successes(rng, 100), _successes(rng, 199), 0.5)
    alarmed = [first_alarm(c, band.threshold(60)) is not None for c in _successes(rng, 500)]
    assert not false_alarms(alarmed, 0.1)["far_lo"] <= 0.1


def test_band_time_varies_and_extends():
    rng = np.random.default_rng(0)
    band = fit_band(_successes(rng, 50), _successes(rng, 50), 0.1)
    thr = band.threshold(80)  # longer than the curves: the last value holds
    assert thr[0] < thr[59] and thr[70] == thr[59]
