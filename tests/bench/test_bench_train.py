"""`tap bench --only train`: the trainer's loop timed with and without prefetching, alone and
beside a second training process, each ratio the ratio of the figures it names."""

from __future__ import annotations

import copy

import pytest
import torch

from tap_core.bench import train as bench_train
from tap_core.bench.train import contiguous_phi
from tap_core.cli.bench import selected
from tap_core.model import MapGELU, TapConfig, TapPolicy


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


def test_the_layouts_it_times_against_are_the_same_policy_in_the_old_layouts():
    """`contiguous_phi` and `aten_gelu_phi` (the bases the channels-last and MapGELU speedups
    are measured against) compute the built policy's actions: the first with contiguous maps,
    the second channels-last with plain nn.GELU in phi."""
    torch.manual_seed(0)
    built = TapPolicy(TapConfig())
    old = contiguous_phi(copy.deepcopy(built))
    aten = bench_train.aten_gelu_phi(copy.deepcopy(built))
    assert not any(isinstance(m, MapGELU) for m in aten.modules())
    assert isinstance(built.phi.feature_act, MapGELU)
    frames = torch.rand(2, 128, 128, 3).permute(0, 3, 1, 2)
    for policy, layout in ((built, torch.channels_last), (old, torch.contiguous_format),
                           (aten, torch.channels_last)):
        assert policy.phi.feature_map(frames).is_contiguous(memory_format=layout)
    with torch.no_grad():
        for other in (old, aten):
            assert torch.allclose(built(frames, next_obs=frames), other(frames, next_obs=frames),
                                  atol=1e-5)


def test_the_step_bound_shares_add_up_and_bound_what_the_convolutions_allow():
    out = bench_train._step_bound(matmul_flops=1e11, n=1)
    shares = [out[f"train.{k}_share"] for k in ("conv", "matmul", "optimizer", "other")]
    assert sum(shares) == pytest.approx(1.0) and all(s >= 0 for s in shares)
    assert 0.7 < out["train.conv_flop_share"] < 0.9  # phi's 3x3 convolutions: most FLOPs
    assert out["train.conv_peak_fraction"] > 0 and out["train.optimizer_share"] > 0
    # the convolutions' own rate bounds the step: even with all else free, no faster
    conv, rest = out["train.conv_flop_share"], 1 - out["train.conv_flop_share"]
    assert out["train.peak_fraction_bound_convs"] == pytest.approx(
        1 / (conv / out["train.conv_peak_fraction"] + rest))
