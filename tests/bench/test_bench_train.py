"""`tap bench --only train`: the trainer's loop timed with and without prefetching, alone and
beside a second training process, each ratio the ratio of the figures it names."""

from __future__ import annotations

import copy

import pytest
import torch

from tap_core.bench import BenchOptions, base_tree, in_tree
from tap_core.bench import train as bench_train
from tap_core.bench.train import contiguous_phi
from tap_core.cli.bench import selected
from tap_core.errors import ConfigError
from tap_core.model import MapGELU, TapConfig, TapPolicy


def test_train_bench_times_the_loop_with_and_without_prefetch(monkeypatch):
    assert selected(["train"]) == ["tap_core.bench.train:bench"]
    calls = []
    real = bench_train._loop_rates

    def short(root, rounds, n):
        calls.append((rounds, n))
        return real(root, 1, 1)

    monkeypatch.setattr(bench_train, "_loop_rates", short)
    picks = iter([False, True])  # the trainer's pick: in turn alone, ahead beside the other
    monkeypatch.setattr(bench_train, "prefetches", lambda cfg: next(picks))
    out = bench_train._loop_figures(3, 3)
    assert calls == [(3, 3), (3, 3)]  # alone, then beside the busy trainer
    assert out["train.loop_ratio"] == pytest.approx(
        out["train.loop_samples_per_s"] / out["train.step_alone_samples_per_s"])
    assert out["train.loop_loaded_ratio"] == out["train.loop_prefetch_loaded_ratio"]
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


def test_the_trainer_is_timed_in_fresh_processes_beside_glibc_and_a_base_tree(
        monkeypatch, tmp_path):
    """`_child_figures`: each round times this tree as it runs, this tree under glibc's own
    malloc settings and the base tree, Stage 1 at the bench's threads and Stage 2 at one, in
    that order; each speedup is the ratio of the figures it names."""
    base = tmp_path / "base"
    (base / "tap_core").mkdir(parents=True)
    (base / "tap_core" / "__init__.py").write_text("")
    calls = []

    def fake(tree, code, args, env=None):
        calls.append((tree, args[1], args[2], dict(env or {})))
        glibc = (env or {}).get("TAP_MALLOC") == "glibc"
        ms = {bench_train.HERE: 100.0, base: 150.0}[tree] * (1.2 if glibc else 1.0)
        return {"ms": ms + len(calls) % 2, "faults": 10.0 if glibc or tree == base else 1.0}

    monkeypatch.setattr(bench_train, "in_tree", fake)
    opts = BenchOptions(base=base)
    out = bench_train._child_figures(base_tree(opts), rounds=2, n=1)
    assert [(c[0], c[1], c[3]) for c in calls[:6]] == [
        # each tree as it runs, whatever TAP_MALLOC the developer's shell exports
        (bench_train.HERE, "inverse_dynamics", {"TAP_MALLOC": ""}),
        (bench_train.HERE, "behavior_cloning", {"TAP_MALLOC": ""}),
        (bench_train.HERE, "inverse_dynamics", {"TAP_MALLOC": "glibc"}),
        (bench_train.HERE, "behavior_cloning", {"TAP_MALLOC": "glibc"}),
        (base, "inverse_dynamics", {"TAP_MALLOC": ""}),
        (base, "behavior_cloning", {"TAP_MALLOC": ""})]
    assert len(calls) == 12 and {c[2] for c in calls if c[1] == "behavior_cloning"} == {"1"}
    for stage in ("stage1", "stage2"):
        ms = out[f"train.{stage}_step_ms"]
        assert out[f"train.{stage}_allocator_speedup"] == pytest.approx(
            out[f"train.{stage}_step_ms_glibc"] / ms)
        assert out[f"train.{stage}_base_speedup"] == pytest.approx(
            out[f"train.{stage}_step_ms_base"] / ms)
        assert out[f"train.{stage}_faults_per_step_glibc"] == 10.0
    with pytest.raises(ConfigError, match="no tap_core"):
        base_tree(BenchOptions(base=tmp_path))


def test_the_timed_child_runs_this_trees_trainer(tmp_path):
    bench_train.write_random_episodes(str(tmp_path))
    out = in_tree(bench_train.HERE, bench_train.STEP_CHILD,
                  [str(tmp_path), "behavior_cloning", "1", "1"])
    assert out["ms"] > 0 and out["faults"] >= 0


def test_step_shares_are_the_kernels_share_of_each_stages_trainer_step():
    shares = bench_train.step_shares(n=1)
    assert set(shares) == {"stage1", "stage2"}
    for kernels, with_gelu in shares.values():
        # the convolutions and matmuls are most of a step, never all of it; the GELUs add
        assert 0.2 < kernels < with_gelu < 1.0
