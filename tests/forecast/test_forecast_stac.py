"""The action-consistency (STAC-like) detector: a policy whose action flips under small
observation noise spreads, a steady one does not; the noise is fixed by its seed; its episodes
go through the protocol and its metric table; an episode without the spread is named."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tap_core.data.episode import Episode
from tap_core.forecast.detectors import ActionConsistency, make_detector
from tap_core.forecast.features import (
    CONSISTENCY,
    ConsistencyConfig,
    EpisodeFeatures,
    action_spread,
    noisy_copies,
)
from tap_core.forecast.metrics import roc_auc
from tap_core.forecast.protocol import evaluate
from tap_core.forecast.tables import metric_table

STEPS = 12


class _Policy:
    """A tiny policy on 32x32 frames: its gripper opens when the frame's mean is above a
    threshold (`flip`: right at the frames' mean, so pixel noise flips it), its translation
    follows the mean brightness a little."""

    conditioning = frozenset({"instruction"})
    input_size = (32, 32)

    def __init__(self, flip: bool, name: str = "toy") -> None:
        self.flip, self.name, self.calls = flip, name, 0

    def predict(self, rgb, *, instruction=None, next_obs=None) -> np.ndarray:
        assert instruction is not None and len(instruction) == len(rgb)
        self.calls += 1
        mean = np.asarray(rgb, float).mean(axis=(1, 2, 3))
        out = np.zeros((len(rgb), 7))
        out[:, 0] = 1e-4 * mean
        out[:, 6] = np.where(mean > 127.5, 1.0, -1.0) if self.flip else 1.0
        return out


class _Chunked(_Policy):
    """The same, acting in chunks of 3 (`predict_chunk`): the spread reads the whole chunk."""

    def predict_chunk(self, rgb, *, instruction=None, next_obs=None) -> np.ndarray:
        a = self.predict(rgb, instruction=instruction)
        return np.stack([a, a, -a], axis=1)  # (B, 3, 7)


def _episode(seed: int = 0) -> Episode:
    rng = np.random.default_rng(seed)
    base = np.full((STEPS + 1, 32, 32, 3), 127.5)
    frames = np.clip(np.rint(base + rng.choice([-0.5, 0.5], base.shape)), 0, 255)
    return Episode(frames=frames.astype(np.uint8), actions=np.zeros((STEPS, 7), np.float32),
                   states=np.zeros((STEPS + 1, 8), np.float32), instruction="push it")


def test_a_flipping_policy_spreads_a_steady_one_does_not():
    cfg = ConsistencyConfig(k=6, pixel_sigma=4.0, shift=2, seed=0, batch=16)
    ep = _episode()
    flip, steady = _Policy(True), _Policy(False)
    s_flip = action_spread(flip, ep, cfg, "u1")
    s_steady = action_spread(steady, ep, cfg, "u1")
    assert s_flip.shape == s_steady.shape == (STEPS, 7)
    assert flip.calls == int(np.ceil(STEPS * cfg.k / cfg.batch))  # batched copies
    assert s_steady[:, 6].max() == 0.0 and s_flip[:, 6].mean() > 0.5  # the gripper flips
    det = ActionConsistency().fit([])  # no training: every dimension at scale 1
    assert det.score(_features(s_flip, False))[-1] > 10 * det.score(_features(s_steady, True))[-1]
    # a chunked policy's spread is over its whole chunk (here the same spread in each step)
    s_chunk = action_spread(_Chunked(True), ep, cfg, "u1")
    np.testing.assert_allclose(s_chunk, s_flip, rtol=1e-5)


def test_the_noise_is_fixed_by_its_seed_and_the_episode():
    ep, policy = _episode(), _Policy(True)
    cfg = ConsistencyConfig(k=4, seed=3)
    a = action_spread(policy, ep, cfg, "u1")
    np.testing.assert_array_equal(a, action_spread(policy, ep, cfg, "u1"))
    assert not np.array_equal(a, action_spread(policy, ep, replace(cfg, seed=4), "u1"))
    assert not np.array_equal(a, action_spread(policy, ep, cfg, "u2"))
    rng = np.random.default_rng(0)
    copies = noisy_copies(ep.frames[0], ConsistencyConfig(k=5, pixel_sigma=0.0, shift=0), rng)
    assert copies.shape == (5, 32, 32, 3) and (copies == ep.frames[0]).all()  # no noise asked
    assert ConsistencyConfig(k=4).tag != ConsistencyConfig(k=8).tag  # cached apart


def _features(spread: np.ndarray, success: bool, eid: int = 0, task: str = "a",
              actions: np.ndarray | None = None) -> EpisodeFeatures:
    t = len(spread)
    acts = np.zeros((t, 7), np.float32) if actions is None else actions
    return EpisodeFeatures(f"u{eid}", eid, "toy", task, "standard", success,
                           {"action": acts, CONSISTENCY: spread.astype(np.float32)})


def test_stac_goes_through_the_protocol_and_its_metrics():
    """Successes from the steady policy, failures from the flipping one: stac ranks them,
    elapsed time cannot; the per-episode table feeds the metric table."""
    cfg = ConsistencyConfig(k=4, seed=0, batch=64)
    episodes = []
    for i in range(24):
        success = i % 2 == 0
        ep = _episode(seed=i)
        spread = action_spread(_Policy(flip=not success), ep, cfg, f"u{i}")
        acts = np.random.default_rng(i).normal(0, 1, (STEPS, 7)).astype(np.float32)
        episodes.append(_features(spread, success, i, task="ab"[i % 4 // 2], actions=acts))
    table, curves = evaluate(episodes, "within_task", ("stac", "elapsed_time"), seed=0,
                             progress=False)
    stac = table[table.detector == "stac"]
    assert len(stac) == len(episodes)
    assert roc_auc(~stac.success.to_numpy(bool), stac.score) == 1.0
    floor = table[table.detector == "elapsed_time"]
    assert roc_auc(~floor.success.to_numpy(bool), floor.score) == 0.5
    assert curves[f"within_task/stac/{episodes[0].uid}"].shape == (STEPS, 3)
    labelled = table.assign(category=np.where(table.success, "success", "execution"),
                            subtype=np.where(table.success, "", "slip"), onset=np.nan)
    metrics = metric_table(labelled, "category", n_boot=50, seed=0)
    row = metrics[(metrics.detector == "stac") & (metrics.category == "all")].iloc[0]
    assert row["roc_auc"] == 1.0 and row["roc_lo"] == 1.0
    assert row["n_failure"] == row["n_success"] == 12
    for alpha in ("0.05", "0.1"):
        assert 0 <= row[f"far@{alpha}"] <= 1 and 0 <= row[f"balanced_accuracy@{alpha}"] <= 1


def test_an_episode_without_the_spread_is_named_and_its_fold_left_out():
    det = make_detector("stac").fit([])
    bare = EpisodeFeatures("u", 7, "toy", "a", "standard", False,
                           {"action": np.zeros((5, 7), np.float32)})
    with pytest.raises(Exception, match="no action spread"):
        det.score(bare)
    notes: list[str] = []
    good = [_features(np.full((5, 7), 0.1 * (i % 2)), i % 2 == 0, i) for i in range(10)]
    table, _ = evaluate([*good, bare], "within_task", ("stac",), progress=False, notes=notes)
    assert notes and all("no action spread" in n for n in notes)
