"""Benchmarks for `tap bench`: each module's `bench(opts: BenchOptions)` returns a dict of
dotted metric names to numbers."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from tap_core.errors import ConfigError


@dataclass
class BenchOptions:
    """What every benchmark may read (the `tap bench` options)."""

    quick: bool = False  # shorter measurements (noisier)
    workers: int = 2  # worker processes where a bench uses them
    only: list[str] = field(default_factory=list)  # run only benches whose entry matches
    base: Path | None = None  # a checkout of another commit (a folder holding tap_core/): the
    # train, experiment and evaluate benches time its code beside this tree's, interleaved


HERE = Path(__file__).resolve().parents[2]  # the tree this tap_core was imported from


def base_tree(opts: BenchOptions) -> Path | None:
    """`opts.base` checked: a folder holding a tap_core package (None without --base)."""
    if opts.base is None:
        return None
    tree = Path(opts.base).resolve()
    if not (tree / "tap_core" / "__init__.py").is_file():
        raise ConfigError(f"--base {opts.base}: no tap_core/ package there (give a checkout, "
                          "e.g. `git worktree add /tmp/base COMMIT`)")
    return tree


def in_tree(tree: Path, code: str, args: list[str], env: dict[str, str] | None = None) -> dict:
    """Run `code` (a script printing a JSON object as its last line) with `tree`'s tap_core
    in a fresh Python, and return that object: how the benches time another commit's code,
    or this tree's under other settings, each in a process of its own."""
    done = subprocess.run([sys.executable, "-c", code, *args], cwd=tree, text=True,
                          capture_output=True,
                          env={**os.environ, "PYTHONPATH": str(tree), **(env or {})})
    if done.returncode:
        raise RuntimeError(f"a timed child in {tree} failed ({done.returncode}): "
                           f"{done.stderr.strip()[-400:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])
