"""Detectors separate synthetic success / failure sequences; the floor does not; a trained
detector survives its files; the splits keep tasks and episodes where they belong."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from synthetic import dataset

from tap_core.errors import AnalysisError
from tap_core.forecast import protocol
from tap_core.forecast.detectors import DETECTORS, ElapsedTime, make_detector
from tap_core.forecast.metrics import episode_score, roc_auc
from tap_core.forecast.protocol import evaluate
from tap_core.forecast.splits import (
    unseen_scenario_folds,
    unseen_task_folds,
    within_task_folds,
)
from tap_core.forecast.trained import load_detector_file, save_detector, train_detector


def _auc(det, episodes) -> float:
    return roc_auc([not e.success for e in episodes], [episode_score(det.score(e))
                                                       for e in episodes])


@pytest.mark.parametrize("name", ["mlp", "lstm", "mahalanobis", "knn", "stac"])
def test_detector_separates_synthetic_failures(name):
    train, test = dataset(seed=0), dataset(seed=1)
    det = make_detector(name, seed=0).fit(train)
    scores = det.score(test[0])
    assert scores.shape == (test[0].num_steps,) and np.isfinite(scores).all()
    assert _auc(det, test) > 0.9


def test_a_detector_on_noise_alone_does_not_separate():
    train, test = dataset(seed=0), dataset(seed=1)
    for e in train + test:  # no drift anywhere: the outcome is not in the features
        rng = np.random.default_rng(e.episode_id)
        e.parts = {k: rng.normal(0, 1, v.shape).astype(np.float32) for k, v in e.parts.items()}
    assert abs(_auc(make_detector("mlp").fit(train), test) - 0.5) < 0.2


def test_elapsed_time_is_the_floor():
    test = dataset(seed=1)
    assert _auc(ElapsedTime(), test) == 0.5  # equal lengths: every episode scores alike
    assert ElapsedTime().score(test[0])[4] == 1.0  # step 4 ends at 1 s (5 Hz)


@pytest.mark.parametrize("name", ["mlp", "lstm", "mahalanobis", "knn", "stac", "elapsed_time"])
def test_trained_detector_round_trip(name, tmp_path):
    episodes = dataset(seed=0)
    trained = train_detector(episodes, name, seed=3, fingerprint="abc")
    path = save_detector(trained, tmp_path)
    back = load_detector_file(path)
    assert back.meta["fingerprint"] == "abc" and back.meta["seed"] == 3
    a, b = trained.curve(episodes[1]), back.curve(episodes[1])
    np.testing.assert_allclose(a["score"], b["score"], rtol=1e-6)
    for alpha in (0.05, 0.1):
        np.testing.assert_allclose(a[f"threshold_{alpha:g}"], b[f"threshold_{alpha:g}"])
        assert a[f"alarm_{alpha:g}"] == b[f"alarm_{alpha:g}"]


def test_unseen_task_folds_hold_out_whole_tasks():
    episodes = dataset(seed=0, per_class=5, tasks=("a", "b", "c"))
    folds = unseen_task_folds(episodes, seed=0)
    assert [f.name for f in folds] == ["a", "b", "c"]
    for f in folds:
        assert {episodes[i].task for i in f.test} == {f.name}
        assert f.name not in {episodes[i].task for i in f.train + f.cal}
        assert all(episodes[i].success for i in f.cal) and not set(f.cal) & set(f.train)
    again = unseen_task_folds(episodes, seed=0)
    assert [f.cal for f in again] == [f.cal for f in folds]  # the seed fixes the draw
    assert [f.cal for f in unseen_task_folds(episodes, seed=1)] != [f.cal for f in folds]


def test_within_task_folds_test_each_episode_once():
    episodes = dataset(seed=0, per_class=10, tasks=("a", "b"))
    folds = within_task_folds(episodes, seed=0, k=5)
    tested = sorted(i for f in folds for i in f.test)
    assert tested == list(range(len(episodes)))
    for f in folds:
        assert not set(f.test) & set(f.train + f.cal)
        assert {episodes[i].task for i in f.test} == {"a", "b"}


def _scenarios(episodes, names):
    """The episodes spread over `names` in turn (synthetic ones are all standard)."""
    return [dataclasses.replace(e, scenario=names[i % len(names)])
            for i, e in enumerate(episodes)]


def test_unseen_scenario_folds_train_on_the_standard_scenario_alone(monkeypatch):
    episodes = _scenarios(dataset(seed=0, per_class=12, tasks=("a", "b")),
                          ("standard", "background", "viewpoint"))
    folds = unseen_scenario_folds(episodes, seed=0)
    assert [f.name for f in folds] == ["background", "viewpoint"]
    for f in folds:
        assert {episodes[i].scenario for i in f.test} == {f.name}
        assert {episodes[i].scenario for i in f.train + f.cal} == {"standard"}
        assert all(episodes[i].success for i in f.cal) and not set(f.cal) & set(f.train)
    assert folds[0].train == folds[1].train and folds[0].cal == folds[1].cal
    tested = sorted(i for f in folds for i in f.test)
    assert tested == [i for i, e in enumerate(episodes) if e.scenario != "standard"]
    with pytest.raises(AnalysisError, match="perturbed"):
        unseen_scenario_folds(dataset(seed=0, per_class=3), seed=0)
    # the folds share their training episodes, so the protocol fits each detector once
    fits = []
    real_fit = protocol.make_detector

    def counting(name, seed=0):
        det = real_fit(name, seed)
        fits.append(name)
        return det

    monkeypatch.setattr(protocol, "make_detector", counting)
    table, _ = evaluate(episodes, "unseen_scenario", ("mlp", "elapsed_time"), seed=0,
                        progress=False)
    assert fits == ["mlp", "elapsed_time"]
    assert sorted(table[table.detector == "mlp"].episode_id) == sorted(
        episodes[i].episode_id for i in tested)
    notes: list[str] = []
    table, _ = evaluate(dataset(seed=0, per_class=3), "unseen_scenario", ("mlp",),
                        progress=False, notes=notes)
    assert table.empty and notes and "unseen_scenario arm: left out" in notes[0]


def test_protocol_scores_every_held_out_episode():
    episodes = dataset(seed=0, per_class=12, tasks=("a", "b", "c"))
    notes: list[str] = []
    table, curves = evaluate(episodes, "unseen_task", ("mlp", "elapsed_time"), seed=0,
                             progress=False, notes=notes)
    assert notes == []
    assert len(table) == 2 * len(episodes) and table["seed"].eq(0).all()
    mlp = table[table.detector == "mlp"]
    assert roc_auc(~mlp.success.to_numpy(bool), mlp.score) > 0.9
    key = f"unseen_task/mlp/{episodes[0].uid}"
    assert curves[key].shape == (episodes[0].num_steps, 3)  # score, alpha 0.05, alpha 0.1


def test_detectors_are_named_once():
    assert set(DETECTORS) == {"mlp", "lstm", "mahalanobis", "knn", "sae", "stac",
                              "elapsed_time"}
