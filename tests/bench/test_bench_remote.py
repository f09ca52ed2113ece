"""`tap bench --only remote`: the served policy's figures are the ratios of the times it names."""

from __future__ import annotations

import pytest

from tap_core.attention.occlusion import windows
from tap_core.bench import BenchOptions
from tap_core.bench.remote import bench


def test_the_remote_bench_names_its_ratio_and_the_occlusion_cost():
    out = bench(BenchOptions(quick=True))
    assert out["remote.step_latency_ratio"] == pytest.approx(
        out["remote.step_ms"] / out["remote.local_step_ms"], rel=1e-2)
    # loopback and msgpack add to the same forward: a served step is never faster by much
    assert out["remote.step_latency_ratio"] > 0.8
    assert out["remote.occlusion_queries_per_map"] == windows((128, 128)) + 2
    assert 0 < out["remote.episodes_per_min"] < 600 and out["remote.occlusion_s_per_map"] > 0
