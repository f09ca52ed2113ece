"""`tap train`: Stage 1 (inverse dynamics), Stage 2 or Standard BC (behavior cloning).

Every option is a TrainConfig field (tap_core/train.py): defaults and help are written there."""

from __future__ import annotations

from collections.abc import Sequence

from tap_core import train as training  # training.train looked up at call time: tests replace it
from tap_core.cli._tyro import parse
from tap_core.train import TrainConfig


def run(argv: Sequence[str], prog: str) -> int:
    """Parse a TrainConfig and train it."""
    cfg = parse(TrainConfig, argv, prog)
    path = training.train(cfg)
    print(f"[train] final checkpoint: {path}")
    return 0
