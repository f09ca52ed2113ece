"""Synthetic per-step feature sequences: successes stay near the origin, failures drift away
in a few dimensions from a step on (their onset), and their action spread under noise (the
stac detector's part, outside the vector) grows from the onset too."""

from __future__ import annotations

import numpy as np

from tap_core.forecast.features import CONSISTENCY, ConsistencyConfig, EpisodeFeatures
from tap_core.workspace import FIXTURES

STORE = f"sqlite:///{FIXTURES / 'results.db'}"
# tap_stage2: carrot on plate (1, 3, 5 succeed; 2, 4, 8 fail), pumpkin left (101-103 succeed);
# 601: the expert, which has no features to read
SUBSET = (1, 2, 3, 4, 5, 8, 101, 102, 103)
SPREAD = ConsistencyConfig(k=2)  # the fixture subset's noise (conftest; `--stac-copies 2`)
WIDTHS = {"phi_pooled": 6, "keypoints": 4, "readout": 3, "action": 7}


def sequence(rng: np.random.Generator, success: bool, *, task: str = "a", steps: int = 40,
             onset: int = 15, drift: float = 2.5, uid: str = "", episode_id: int = 0,
             model: str = "arm") -> EpisodeFeatures:
    x = rng.normal(0, 1, (steps, sum(WIDTHS.values())))
    if not success:
        ramp = np.clip((np.arange(steps) - onset) / 5, 0, 1)[:, None]
        x[:, :3] += drift * ramp
    parts, start = {}, 0
    for name, width in WIDTHS.items():
        parts[name] = x[:, start : start + width].astype(np.float32)
        start += width
    spread = np.abs(rng.normal(0, 0.01, (steps, 7)))
    if not success:
        spread += 0.03 * ramp
    parts[CONSISTENCY] = spread.astype(np.float32)
    return EpisodeFeatures(uid or f"u{episode_id}", episode_id, model, task, "standard",
                           success, parts)


def dataset(seed: int = 0, per_class: int = 30, tasks: tuple[str, ...] = ("a",),
            model: str = "arm") -> list[EpisodeFeatures]:
    rng = np.random.default_rng(seed)
    out = []
    for task in tasks:
        for k in range(2 * per_class):
            out.append(sequence(rng, k % 2 == 0, task=task, episode_id=len(out) + seed * 10_000,
                                model=model))
    return out
