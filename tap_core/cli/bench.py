"""`tap bench`: measure what the issues name, side by side in one run.

Each entry of BENCHES is "module:function"; the function takes a BenchOptions and returns a
dict of dotted metric names to numbers."""

from __future__ import annotations

import importlib
import json
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

from tap_core.bench import BenchOptions
from tap_core.cli._tyro import parse

BENCHES = [
    "tap_core.bench.sim:bench",
    "tap_core.bench.train:bench",
    "tap_core.bench.attention:bench",
    "tap_core.bench.play:bench",
    "tap_core.bench.data:bench",
    "tap_core.bench.robustness:bench",
    "tap_core.bench.evaluate:bench",
    "tap_core.bench.lerobot:bench",
    "tap_core.bench.adapters:bench",
    "tap_core.bench.replay:bench",
    "tap_core.bench.experiment:bench",
    "tap_core.bench.cluster:bench",
    "tap_core.bench.workspace:bench",
    "tap_core.bench.remote:bench",
    "tap_core.bench.forecast:bench",
    "tap_core.bench.features:bench",
]


@dataclass
class BenchArgs:
    """Measure speed figures and write JSON."""

    options: tyro.conf.OmitArgPrefixes[BenchOptions]
    json: Path | None = None  # write the metrics to this JSON file


def selected(only: Sequence[str]) -> list[str]:
    """The BENCHES entries that match one of `only` (all when empty)."""
    return [e for e in BENCHES if not only or any(e.startswith(o) or o in e for o in only)]


def run_benches(opts: BenchOptions) -> tuple[dict[str, float], dict[str, str]]:
    """Run the selected benches in order: their metrics in one dict, and the benches that could
    not be measured (entry -> why). One bench that fails never stops the others."""
    results: dict[str, float] = {}
    missing: dict[str, str] = {}
    for entry in selected(opts.only):
        module, func = entry.split(":")
        t0 = time.perf_counter()
        print(f"[bench] {entry} ...", flush=True)
        try:
            results.update(getattr(importlib.import_module(module), func)(opts))
        except Exception as err:  # noqa: BLE001 - a bench's failure is reported, not raised
            missing[entry] = f"{type(err).__name__}: {err}"
            print(f"[bench] {entry} MISSING: {missing[entry]}", flush=True)
            continue
        print(f"[bench] {entry} done in {time.perf_counter() - t0:.1f} s", flush=True)
    return results, missing


def _meta() -> dict:

    return {"python": platform.python_version(), "torch": torch.__version__,
            "threads": torch.get_num_threads(), "machine": platform.machine(),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S")}


def run(argv: Sequence[str], prog: str) -> int:
    """Run the benches, print a table, write JSON if asked."""

    args = parse(BenchArgs, argv, prog)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    results, missing = run_benches(args.options)
    width = max((len(k) for k in [*results, *missing]), default=10)
    print(f"\n{'metric'.ljust(width)}  value")
    for key, value in results.items():
        print(f"{key.ljust(width)}  {value:.4g}")
    for entry, why in missing.items():
        print(f"{entry.ljust(width)}  missing: {why}")
    if args.json:
        args.json.write_text(json.dumps({**results, "_missing": missing, "_meta": _meta()},
                                        indent=2))
        print(f"wrote {args.json}")
    return 1 if missing else 0
