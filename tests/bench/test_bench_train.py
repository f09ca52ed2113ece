"""`tap bench --only train`: the trainer's loop timed with and without prefetching, alone and
beside a second training process, each ratio the ratio of the figures it names."""

from __future__ import annotations

import pytest

from tap_core.bench import train as bench_train
from tap_core.cli.bench import selected


def test_train_bench_times_the_loop_with_and_without_prefetch(monkeypatch):
    assert selected(["train"]) == ["tap_core.bench.train:bench"]
    calls = []
    real = bench_train._loop_rates

    def short(root, rounds, n):
        calls.append((rounds, n))
        return real(root, 1, 1)

    monkeypatch.setattr(bench_train, "_loop_rates", short)
    out = bench_train._loop_figures(3, 3)
    assert calls == [(3, 3), (3, 3)]  # alone, then beside the busy trainer
    assert all(v > 0 for v in out.values())
    for prefix in ("train.", "train.loaded_"):
        assert out[f"{prefix}prefetch_speedup"] == pytest.approx(
            out[f"{prefix}loop_prefetch_samples_per_s"] / out[f"{prefix}loop_samples_per_s"])
    assert out["train.loop_prefetch_ratio"] == pytest.approx(
        out["train.loop_prefetch_samples_per_s"] / out["train.step_alone_samples_per_s"])
    assert out["train.loop_prefetch_loaded_ratio"] == pytest.approx(
        out["train.loaded_loop_prefetch_samples_per_s"]
        / out["train.loaded_step_alone_samples_per_s"])
