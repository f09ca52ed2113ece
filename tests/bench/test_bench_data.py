"""`tap bench --only data`: the storage figures exist, and compression really shrinks play."""

from __future__ import annotations

from tap_core.bench import BenchOptions
from tap_core.bench.data import bench
from tap_core.cli.bench import selected


def test_data_bench_is_registered_and_reports_both_storages():
    assert selected(["data"]) == ["tap_core.bench.data:bench"]
    out = bench(BenchOptions(quick=True))
    assert out["data.mb_per_robot_hour_npy"] > 5 * out["data.mb_per_robot_hour"] > 0
    assert out["data.batch_ms_zstd"] > 0 and out["data.batch_ms_npy"] > 0
