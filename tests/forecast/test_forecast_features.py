"""Features of fixture episodes are the policy's own forward on the re-rendered frames, are
cached per (checkpoint, episode), and every episode a detector cannot read is said so; each
failure's category and onset come from a person's label before the suggestion."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from tap_core import checkpoint
from tap_core.evaluation.replay import replay_source
from tap_core.forecast import features as forecast_features
from tap_core.forecast.features import PARTS, fingerprint_of, native_checkpoint, store_features
from tap_core.forecast.labels import SUCCESS, episode_labels, store_episodes
from tap_core.model import frames_to_tensor
from tap_core.sim import make_env
from tap_core.store import LabelStore
from tap_core.workspace import FIXTURES


@torch.no_grad()
def test_features_equal_a_direct_forward_on_the_restored_frames(fixture_rows, feature_cache):
    rows, _, roots = fixture_rows
    row = next(r for r in rows if r["id"] == 2)
    feats = next(f for f in feature_cache[1] if f.episode_id == 2)
    src = replay_source(row, roots)
    env = make_env(src.task, src.perturbation, seed=src.seed)
    try:
        frames = [env.reset(seed=src.seed).rgb]
        env.restore(src.trace.states[0], render=False)
        frames.append(env.restore(src.trace.states[1]).rgb)
    finally:
        env.close()
    policy = checkpoint.load(native_checkpoint(row, roots)).eval()
    x = frames_to_tensor(np.stack(frames))  # (2, 3, H, W): steps 0 and 1
    words, padding, film = policy.psi(policy.encode_instruction([src.trace.instruction] * 2))
    pooled = policy.phi.feature_map(x, film).mean(dim=(2, 3))
    readout = policy.f_theta(policy.phi(x, film), words, "goal_instruction", padding)
    np.testing.assert_allclose(feats.parts["phi_pooled"][:2], pooled.numpy(), atol=1e-5)
    np.testing.assert_allclose(feats.parts["readout"][:2], readout.numpy(), atol=1e-5)
    np.testing.assert_allclose(feats.parts["action"][:2], src.trace.actions[:2], atol=1e-6)
    acted = policy.denormalize(policy.head(readout)).numpy()
    # the reset frame is the one the policy saw: it acts as it did; later restored frames show
    # the state itself, which a rollout's frame lags by a substep (tap_core.evaluation.replay)
    np.testing.assert_allclose(acted[0], src.trace.actions[0], atol=1e-4)
    assert np.abs(acted[1] - src.trace.actions[1]).max() < 0.05
    assert feats.x.shape == (row["steps"], sum(feats.parts[p].shape[1] for p in PARTS))


def test_cache_round_trip(fixture_rows, feature_cache, monkeypatch):
    rows, _, roots = fixture_rows
    cache, feats = feature_cache
    fp = fingerprint_of(rows, roots)["tap_stage2"]
    first = feats[0]
    back = cache.load(fp, first.uid, first.num_steps)
    for p in PARTS:
        np.testing.assert_array_equal(back[p], first.parts[p])
    assert cache.load(fp, first.uid, first.num_steps + 1) is None  # another length
    assert cache.load("0" * 16, first.uid) is None  # another checkpoint

    def no_render(*args, **kwargs):
        raise AssertionError("a cached episode was rendered again")

    monkeypatch.setattr(forecast_features, "compute", no_render)
    again, skipped = store_features(rows, roots, cache, progress=False)
    assert skipped == [] and [e.uid for e in again] == [e.uid for e in feats]
    np.testing.assert_array_equal(again[0].x, first.x)


def test_episodes_without_a_native_policy_are_reported(fixture_rows, tmp_path):
    _, _, roots = fixture_rows
    rows, _, _ = store_episodes(f"sqlite:///{FIXTURES / 'results.db'}")
    expert = [r for r in rows if r["model"] == "expert"][:2]
    feats, skipped = store_features(expert, roots, forecast_features.FeatureCache(tmp_path),
                                    progress=False)
    assert feats == [] and len(skipped) == 2 and "native" in skipped[0]


def test_a_persons_label_comes_before_the_suggestion(tmp_path):
    db = tmp_path / "results.db"
    shutil.copy2(FIXTURES / "results.db", db)
    store = LabelStore(f"sqlite:///{db}")
    try:
        rows = [store.episode(i) for i in (1, 2, 4)]
        assert rows[1]["suggestion"]["onset_frame"] == 26  # semantic / repetitive looping
        store.add_label(4, "ann", "execution", "slip", onset_frame=12)
        store.add_label(4, "bob", "execution", "slip", onset_frame=20)
        labels = episode_labels(rows, store).set_index("episode_id")
    finally:
        store.close()
    assert labels.at[1, "category"] == SUCCESS and np.isnan(labels.at[1, "onset"])
    assert (labels.at[2, "category"], labels.at[2, "onset"]) == ("semantic", 26)
    assert labels.at[2, "onset_source"] == "suggestion"
    assert (labels.at[4, "category"], labels.at[4, "subtype"]) == ("execution", "slip")
    assert (labels.at[4, "onset"], labels.at[4, "onset_source"]) == (16.0, "person")


@pytest.mark.parametrize("ckpt", ["expert", "", "qwen_fast:some/folder", "missing.safetensors"])
def test_only_native_checkpoints_are_white_box(ckpt):
    assert native_checkpoint({"checkpoint": ckpt}, [FIXTURES]) is None
