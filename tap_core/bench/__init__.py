"""Benchmarks for `tap bench`: each module's `bench(opts: BenchOptions)` returns a dict of
dotted metric names to numbers."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class BenchOptions:
    """What every benchmark may read (the `tap bench` options)."""

    quick: bool = False  # shorter measurements (noisier)
    workers: int = 2  # worker processes where a bench uses them
    only: list[str] = field(default_factory=list)  # run only benches whose entry matches
