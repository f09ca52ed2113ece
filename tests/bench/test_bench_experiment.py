"""`tap bench --only experiment`: with --base TREE each tree's plan priced by its own code in a
fresh process, base and this tree in turn, medians per phase; and the plan's floor."""

from __future__ import annotations

import pytest

from tap_core.bench import HERE
from tap_core.bench import experiment as bench_experiment
from tap_core.experiment.planning import PhaseCost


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


def test_the_floor_cuts_only_the_training_phases_to_their_kernel_share():
    rows = [PhaseCost(phase, "", minutes, "")
            for phase, minutes in (("play", 6.0), ("stage1", 16.0), ("policies", 32.0),
                                   ("test", 4.0))]
    out = bench_experiment.floor_minutes(rows, {"stage1": (0.5, 0.75), "stage2": (0.25, 0.5)})
    assert out["experiment.floor_min.kernels"] == 6.0 + 8.0 + 8.0 + 4.0
    assert out["experiment.floor_min.kernels_gelu"] == 6.0 + 12.0 + 16.0 + 4.0
    assert out["experiment.kernel_share.stage2"] == 0.25
    assert out["experiment.kernel_gelu_share.stage1"] == 0.75
