"""Replays a labeller waits for: simulate and render a stored 60-step failure at 384 px from
both cameras (`replay.s_per_episode_384`, target at most 2 s) and the camera frame rate."""

from __future__ import annotations

from tap_core.bench import BenchOptions


def bench(opts: BenchOptions) -> dict[str, float]:
    """`replay.s_per_episode_384`, `replay.render_fps_384` and the parts behind them."""
    from tap_core.evaluation.replay import bench_replay

    return bench_replay()
