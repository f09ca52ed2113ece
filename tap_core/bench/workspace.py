"""Workspace seeding speed: `workspace.seed_s` (a fresh workspace from fixtures/, file by file
with its manifest) beside `workspace.copytree_s` (a plain copy of the same tree, the old
seeding) in the same run, and `workspace.resync_s` (a process's check of a seeded one)."""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

from tap_core import workspace
from tap_core.bench import BenchOptions


def bench(opts: BenchOptions) -> dict[str, float]:
    """`workspace.seed_s`, `workspace.copytree_s`, `workspace.seed_ratio`, `workspace.resync_s`
    (best of `repeats`, interleaved)."""
    repeats = 2 if opts.quick else 5
    seed, copy, resync = [], [], []
    with tempfile.TemporaryDirectory(prefix="tap-workspace-bench-") as base:
        for i in range(repeats):
            root = Path(base) / f"ws{i}"
            t = time.perf_counter()
            workspace.seed_workspace(root)
            seed.append(time.perf_counter() - t)
            t = time.perf_counter()
            workspace.seed_workspace(root)
            resync.append(time.perf_counter() - t)
            t = time.perf_counter()
            shutil.copytree(workspace.FIXTURES, Path(base) / f"copy{i}")
            copy.append(time.perf_counter() - t)
    return {"workspace.seed_s": min(seed), "workspace.copytree_s": min(copy),
            "workspace.seed_ratio": min(seed) / min(copy), "workspace.resync_s": min(resync)}
