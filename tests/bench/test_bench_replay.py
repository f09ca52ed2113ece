"""`tap bench --only replay`: every figure is measured on the fixture episode, whatever the
machine renders (the replay restores stored states, so no fixture check can refuse it)."""

from __future__ import annotations

import pytest

from tap_core.bench import BenchOptions
from tap_core.bench.replay import bench
from tap_core.cli.bench import selected


def test_replay_bench_measures_restore_beside_resimulation():
    assert selected(["replay"]) == ["tap_core.bench.replay:bench"]
    out = bench(BenchOptions(quick=True))
    for key in ("replay.s_per_episode_384", "replay.s_per_episode_384_no_policy",
                "replay.s_per_episode_384_resimulated", "replay.restore_speedup",
                "replay.render_fps_384", "replay.encode_s_384"):
        assert out[key] > 0, key
    assert out["replay.policy_s_384"] > 0  # the agreement was measured with the policy
    # the speed-up is the ratio of the two times it names (resimulated over restored), not
    # its inverse: rendering dominates both, so no fixed bound on it holds on every machine
    ratio = out["replay.s_per_episode_384_resimulated"] / out["replay.s_per_episode_384"]
    assert out["replay.restore_speedup"] == pytest.approx(ratio, rel=0.02)
