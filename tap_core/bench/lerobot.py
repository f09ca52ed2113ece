"""LeRobot v3.0 import speed: `lerobot.import_frames_per_s` on a small exported dataset."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from tap_core.bench import BenchOptions
from tap_core.data.episode import Episode
from tap_core.data.lerobot import export_lerobot, import_lerobot


def bench(opts: BenchOptions) -> dict[str, float]:
    """`lerobot.import_frames_per_s`."""
    episodes, steps = (2, 20) if opts.quick else (4, 30)
    return {"lerobot.import_frames_per_s": bench_import(episodes=episodes, steps=steps)}


# ----- benchmark ---------------------------------------------------------------------------------
def bench_import(tmpdir: str | os.PathLike | None = None, *, episodes: int = 4, steps: int = 30,
                 size: int = 128, codec: str | None = "auto") -> float:
    """Frames per second of `import_lerobot` on a small exported dataset (synthetic frames:
    moving gradients; `episodes` x (`steps` + 1) frames of `size` px). For
    `tap bench` as `lerobot.import_frames_per_s`."""
    own = tmpdir is None
    base = Path(tempfile.mkdtemp(prefix="tap-lerobot-bench-") if own else tmpdir)
    try:
        rng = np.random.default_rng(0)
        yy, xx = np.mgrid[:size, :size]
        eps = []
        for e in range(episodes):
            frames = np.stack([np.stack([(xx + 3 * i + e) % 256, (yy * 2) % 256,
                                         np.full_like(xx, 60 + 4 * i)], -1)
                               for i in range(steps + 1)]).astype(np.uint8)
            eps.append(Episode(frames=frames,
                               actions=rng.uniform(-0.05, 0.05, (steps, 7)).astype(np.float32),
                               states=rng.normal(size=(steps + 1, 13)).astype(np.float32),
                               instruction="put the carrot on the plate", source="expert"))
        ds = export_lerobot(eps, base / "dataset", codec=codec, overwrite=True)
        out = base / f"imported-{uuid.uuid4().hex[:6]}"
        t0 = time.perf_counter()
        paths = import_lerobot(ds, out)
        dt = time.perf_counter() - t0
        frames = sum(int(json.loads((p / "meta.json").read_text())["num_steps"]) + 1
                     for p in paths)
        return frames / max(dt, 1e-9)
    finally:
        if own:
            shutil.rmtree(base, ignore_errors=True)
