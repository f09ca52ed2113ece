"""`tap bench`: measure what the issues name, side by side in one run.

Each entry of BENCHES is "module:function"; the function takes the parsed
arguments and returns a dict of dotted metric names to numbers."""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import time
from pathlib import Path

import torch

BENCHES = [
    "tap_core.bench.sim:bench",
    "tap_core.bench.train:bench",
    "tap_core.bench.attention:bench",
    "tap_core.bench.play:bench",
    "tap_core.bench.robustness:bench",
    "tap_core.bench.evaluate:bench",
]


def run_benches(args: argparse.Namespace) -> dict[str, float]:
    results: dict[str, float] = {}
    for entry in BENCHES:
        if args.only and not any(entry.startswith(o) or o in entry for o in args.only):
            continue
        module, func = entry.split(":")
        t0 = time.perf_counter()
        print(f"[bench] {entry} ...", flush=True)
        results.update(getattr(importlib.import_module(module), func)(args))
        print(f"[bench] {entry} done in {time.perf_counter() - t0:.1f} s", flush=True)
    return results


def _cmd(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, torch.get_num_threads()))
    results = run_benches(args)
    width = max((len(k) for k in results), default=10)
    print(f"\n{'metric'.ljust(width)}  value")
    for key, value in results.items():
        print(f"{key.ljust(width)}  {value:.4g}")
    if args.json:
        payload = {
            **results,
            "_meta": {
                "python": platform.python_version(),
                "torch": torch.__version__,
                "threads": torch.get_num_threads(),
                "machine": platform.machine(),
                "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
            },
        }
        Path(args.json).write_text(json.dumps(payload, indent=2))
        print(f"wrote {args.json}")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="measure speed figures and write JSON")
    p.add_argument("--json", help="write the metrics to this JSON file")
    p.add_argument("--only", nargs="*", default=[], help="run only benches whose entry matches")
    p.add_argument("--quick", action="store_true", help="shorter measurements (noisier)")
    p.add_argument("--workers", type=int, default=2, help="worker processes where a bench uses them")
    p.set_defaults(func=_cmd)
