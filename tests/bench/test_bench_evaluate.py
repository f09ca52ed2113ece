"""`tap bench --only evaluate --base TREE`: an evaluation trial's ms per step in each tree, in
fresh processes, base and this tree in turn, medians."""

from __future__ import annotations

import pytest

from tap_core.bench import HERE, in_tree
from tap_core.bench import evaluate as bench_evaluate
from tap_core.evaluation.protocol import EXPERT


def test_the_base_trees_trials_are_timed_in_turn_with_this_ones(monkeypatch, tmp_path):
    calls = []

    def fake(tree, code, args, env=None):
        calls.append((tree, args))
        return {"step_ms": {tmp_path: 10.0, HERE: 8.0}[tree] + len(calls)}

    monkeypatch.setattr(bench_evaluate, "in_tree", fake)
    out = bench_evaluate._beside_base(tmp_path, "ckpt.safetensors", trials=4, rounds=3)
    assert calls == [(t, ["ckpt.safetensors", "4"]) for t in (tmp_path, HERE) * 3]
    assert out["eval.base_trial_step_ms"] == 13.0  # median of 11, 13 and 15
    assert out["eval.trial_step_ms"] == 12.0  # of 10, 12 and 14
    assert out["eval.base_speedup"] == pytest.approx(13.0 / 12.0)


def test_the_timed_trial_runs_an_evaluation_trial_of_this_tree():
    out = in_tree(HERE, bench_evaluate.TRIAL_CHILD, [EXPERT, "1"])
    assert 0.5 < out["step_ms"] < 1000  # a real step: physics, a render, the expert's act
