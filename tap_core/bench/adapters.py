"""Qwen2.5-VL FAST adapter on the tiny model: ms per action and per Grad-CAM map (and the
FLOP counts `tap_core.policies.bench.bench_qwen_tiny` reports beside them)."""

from __future__ import annotations

from tap_core.bench import BenchOptions


def bench(opts: BenchOptions) -> dict[str, float]:
    """`adapter.qwen_tiny_ms_per_action`, `adapter.qwen_tiny_gradcam_ms`, ..."""
    from tap_core.policies.bench import bench_qwen_tiny

    return bench_qwen_tiny(rounds=2 if opts.quick else 5)
