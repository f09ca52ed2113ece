"""`tap bench --only experiment --base TREE`: each tree's plan priced by its own code in a
fresh process, base and this tree in turn, medians per phase."""

from __future__ import annotations

import pytest

from tap_core.bench import HERE
from tap_core.bench import experiment as bench_experiment


def test_the_base_trees_plan_is_priced_in_turn_with_this_ones(monkeypatch, tmp_path):
    calls = []

    def fake(tree, code, args, env=None):
        calls.append(tree)
        stage1 = {tmp_path: 20.0, HERE: 15.0}[tree] + len(calls)
        return {"total": stage1 + 30.0, "play": 5.0, "stage1": stage1}

    monkeypatch.setattr(bench_experiment, "in_tree", fake)
    out = bench_experiment._beside_base(tmp_path, workers=2, rounds=2)
    assert calls == [tmp_path, HERE, tmp_path, HERE]
    assert out["experiment.base_min.stage1"] == 22.0  # median of 21 and 23
    assert out["experiment.tree_min.stage1"] == 18.0  # of 17 and 19
    assert out["experiment.tree_min.play"] == out["experiment.base_min.play"] == 5.0
    assert out["experiment.base_total_ratio"] == pytest.approx(48.0 / 52.0)
