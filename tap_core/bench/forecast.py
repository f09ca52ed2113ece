"""Failure-forecast speed: the fixture detector (`fixtures/forecast/tap_stage2-mlp.npz`, the
probe `tap forecast train` fit) scoring one step as an online alarm would, each step's
features arriving alone (`forecast.score_ms_per_step`, the issue's goal: at most 1 ms), the
same over a whole episode at once, and what the features themselves cost per step (restore,
render at the policy camera, the policy's forward) on a stored 60-step fixture episode."""

from __future__ import annotations

import dataclasses
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from tap_core.bench import BenchOptions
from tap_core.forecast.features import EpisodeFeatures, FeatureCache, store_features
from tap_core.forecast.labels import store_episodes
from tap_core.forecast.trained import load_detector_file
from tap_core.workspace import FIXTURES

EPISODE = 67  # a fixture failure: tap_stage2, carrot on plate, background, 60 steps
DETECTOR = FIXTURES / "forecast" / "tap_stage2-mlp.npz"


def _features(tmp: Path) -> tuple[EpisodeFeatures, float]:
    """The fixture episode's features computed now (an empty cache), and the seconds taken."""
    rows, _, roots = store_episodes(f"sqlite:///{FIXTURES / 'results.db'}")
    row = next(r for r in rows if r["id"] == EPISODE)
    cache = FeatureCache(tmp)
    store_features([row], roots, cache, progress=False)  # loads the checkpoint once
    shutil.rmtree(tmp)
    t0 = time.perf_counter()
    (feats,), _ = store_features([row], roots, FeatureCache(tmp), progress=False)
    return feats, time.perf_counter() - t0


def _one_step(feats: EpisodeFeatures, t: int) -> EpisodeFeatures:
    return dataclasses.replace(feats, parts={k: v[t : t + 1] for k, v in feats.parts.items()})


def bench(opts: BenchOptions) -> dict[str, float]:
    """`forecast.score_ms_per_step` (median over the episode's steps, each scored alone with
    its alarm check), `forecast.score_ms_per_step_batched` (the whole episode in one call, per
    step) and `forecast.features_ms_per_step`."""
    trained = load_detector_file(DETECTOR)
    with tempfile.TemporaryDirectory() as tmp:
        feats, feature_s = _features(Path(tmp) / "cache")
    steps = [_one_step(feats, t) for t in range(feats.num_steps)]
    threshold = trained.bands[0.1].threshold(feats.num_steps)
    rounds = 3 if opts.quick else 20
    per_step, alarms = [], 0
    for _ in range(rounds):
        for t, one in enumerate(steps):
            t0 = time.perf_counter()
            alarms += bool(trained.detector.score(one)[0] > threshold[t])
            per_step.append(time.perf_counter() - t0)
    batched = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        trained.curve(feats)
        batched.append((time.perf_counter() - t0) / feats.num_steps)
    return {"forecast.score_ms_per_step": 1e3 * float(np.median(per_step)),
            "forecast.score_ms_per_step_batched": 1e3 * float(np.median(batched)),
            "forecast.features_ms_per_step": 1e3 * feature_s / feats.num_steps}
