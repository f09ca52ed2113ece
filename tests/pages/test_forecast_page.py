"""The failure forecast on the pages: the results page's table and ROC curves from the
fixture forecast, and one episode's held-out curve with its thresholds and alarms
(tap_core/views/forecast.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from streamlit.testing.v1 import AppTest

from tap_core.forecast.metrics import first_alarm, roc_auc
from tap_core.store import LabelStore
from tap_core.views import forecast as views
from tap_core.workspace import FIXTURES

PAGE = str(Path(__file__).resolve().parents[2] / "pages" / "forecast.py")
TABLE = pd.read_csv(views.FORECAST_DIR / "episodes.csv.gz")


@pytest.fixture(scope="module")
def fixture_episodes() -> list[dict]:
    store = LabelStore(f"sqlite:///{FIXTURES / 'results.db'}", read_only=True)
    try:
        return store.episodes()
    finally:
        store.close()


def test_the_page_shows_the_metric_table_and_the_roc_curves():
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    assert not at.exception and not at.error
    shown = at.dataframe[0].value
    metrics = pd.read_csv(views.FORECAST_DIR / views.BY["category"])
    unseen = metrics[metrics.split == "unseen_task"].reset_index(drop=True)
    assert len(shown) == len(unseen)
    assert np.allclose(shown["ROC-AUC"], unseen["roc_auc"])
    assert np.allclose(shown["false alarms"], unseen["far@0.1"])  # the last alpha by default
    assert len(at.image) == 1
    at.selectbox[0].set_value("within_task").run()
    within = metrics[metrics.split == "within_task"].reset_index(drop=True)
    assert np.allclose(at.dataframe[0].value["ROC-AUC"], within["roc_auc"])
    at.radio[0].set_value("scenario").run()
    assert "scenario" in at.dataframe[0].value.columns and not at.exception
    at.selectbox[0].set_value("unseen_scenario").run()
    shown = at.dataframe[0].value  # trained on the standard scenario: none of its rows here
    assert len(shown) and "standard" not in set(shown["scenario"]) and not at.exception
    at.radio[0].set_value("subtype").run()
    by_subtype = pd.read_csv(views.FORECAST_DIR / views.BY["subtype"])
    assert len(at.dataframe[0].value) == (by_subtype.split == "unseen_scenario").sum()


def test_each_roc_curve_has_the_tables_auc():
    """The curves span (0, 0) to (1, 1), rise, and their area is the Mann-Whitney ROC-AUC of
    the same episodes (ties counting one half)."""
    points = views.roc_points("unseen_task", "semantic")
    rows = TABLE[TABLE.split == "unseen_task"]
    assert {det for det, _ in points} == set(rows.detector)
    for (det, arm), (fpr, tpr) in points.items():
        g = rows[(rows.detector == det) & (rows.model == arm)]
        g = g[g.success.astype(bool) | (g.category == "semantic")]
        assert (fpr[0], tpr[0], fpr[-1], tpr[-1]) == (0, 0, 1, 1)
        assert np.all(np.diff(fpr) >= 0) and np.all(np.diff(tpr) >= 0)
        assert np.trapezoid(tpr, fpr) == pytest.approx(roc_auc(~g.success.astype(bool),
                                                               g.score), abs=1e-9)


def test_an_episode_forecast_is_its_held_out_curve_with_its_alarms(fixture_episodes):
    scored = set(TABLE.uid)
    ep = next(e for e in fixture_episodes if e["uid"] in scored and not e["success"])
    fc = views.episode_forecast(ep)
    assert not isinstance(fc, str)
    row = TABLE[(TABLE.uid == ep["uid"]) & (TABLE.split == views.SPLIT)
                & (TABLE.detector == views.DETECTOR)].iloc[0]
    assert len(fc.score) == ep["steps"] == row.length and fc.arm == ep["model"]
    assert max(fc.score[: fc.cutoff]) == pytest.approx(row.score, rel=1e-2)  # float16 curves
    for a, thr in fc.thresholds.items():
        assert len(thr) == len(fc.score)
        assert fc.alarms[a] == first_alarm(fc.score, thr, fc.cutoff) or (
            abs(fc.score[fc.alarms[a] or 0] - thr[fc.alarms[a] or 0]) < 1e-2)  # float16 ties
    assert "held out" in views.forecast_caption(fc, 10, "labelled onset")


def test_no_forecast_says_why(fixture_episodes):
    expert = next(e for e in fixture_episodes if e["model"] not in set(TABLE.model))
    assert "not of" in views.episode_forecast(expert)
    assert "imported video" in views.episode_forecast({"source": "import", "model": "x"})
    unscored = {"model": "tap_stage2", "uid": "not-a-stored-uid"}
    assert "not among" in views.episode_forecast(unscored)


def test_the_onset_shown_is_a_persons_else_the_suggestions_but_never_while_blind():
    ep = {"suggestion": {"onset_frame": 12}}
    assert views.forecast_onset(30, ep, blind=False) == (30, "labelled onset")
    assert views.forecast_onset(None, ep, blind=False) == (12, "suggested onset")
    assert views.forecast_onset(None, ep, blind=True) == (None, "")


def test_the_queue_orders_by_forecast(fixture_episodes):
    class Store:
        def episodes(self, failures_only=False):
            return [e for e in fixture_episodes if not e["success"]]

    listed = pd.DataFrame({"id": [e["id"] for e in Store().episodes()][:40]})
    ordered = views.order_by_forecast(listed, Store())
    assert sorted(ordered.id) == sorted(listed.id)
    mine = TABLE[(TABLE.split == views.SPLIT) & (TABLE.detector == views.DETECTOR)]
    score = dict(zip(mine.uid, mine.score, strict=True))
    uid = {e["id"]: e["uid"] for e in fixture_episodes}
    scores = [score.get(uid[i], np.nan) for i in ordered.id]
    known = [s for s in scores if not np.isnan(s)]
    assert known == sorted(known, reverse=True) and len(known) > 10
    assert all(np.isnan(s) for s in scores[len(known):])  # unscored ones last
