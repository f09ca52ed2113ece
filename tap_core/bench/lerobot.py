"""LeRobot v3.0 import speed: `lerobot.import_frames_per_s`."""

from __future__ import annotations

from tap_core.bench import BenchOptions


def bench(opts: BenchOptions) -> dict[str, float]:
    """Frames per second of `import_lerobot` on a small synthetic export."""
    from tap_core.data.lerobot import bench_import

    episodes, steps = (2, 10) if opts.quick else (4, 30)
    return {"lerobot.import_frames_per_s": bench_import(episodes=episodes, steps=steps)}
