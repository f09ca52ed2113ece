"""Features of fixture episodes are the policy's own forward on the re-rendered frames, are
cached per (checkpoint, episode), and every episode a detector cannot read is said so; each
failure's category and onset come from a person's label before the suggestion."""

from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from tap_core import checkpoint
from tap_core.evaluation.replay import replay_source
from tap_core.forecast import features as forecast_features
from tap_core.forecast.features import (
    CONSISTENCY,
    PARTS,
    feature_source,
    fingerprint_of,
    native_checkpoint,
    store_features,
)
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
    assert feats == [] and len(skipped) == 2 and "expert" in skipped[0]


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
    assert feature_source({"checkpoint": ckpt}, [FIXTURES]) is None  # expert, none or missing


def _as_policy(row: dict, checkpoint: str) -> dict:
    """A fixture episode as if another policy had run it (its trace, states and outcome)."""
    return {**row, "checkpoint": checkpoint, "model": "other", "uid": f"{row['uid']}-other"}


def test_a_qwen_fast_episode_gets_its_last_hidden_state(fixture_rows, tmp_path):
    from tap_core.policies.base import load_policy
    from tap_core.policies.qwen import resize_frames
    from tap_core.policies.tiny import write_tiny_qwen

    rows, _, roots = fixture_rows
    folder = write_tiny_qwen(tmp_path / "models" / "tap-tiny")
    row = _as_policy(next(r for r in rows if r["id"] == 2), f"qwen_fast:{folder}")
    source = feature_source(row, [*roots, tmp_path])
    assert source.kind == "hidden" and not source.note
    notes: list[str] = []
    cache = forecast_features.FeatureCache(tmp_path / "cache")
    (feats,), skipped = store_features([row], [*roots, tmp_path], cache, progress=False,
                                       notes=notes)
    assert skipped == [] and notes == []
    assert feats.part_names == ["hidden", "action"]
    hidden = feats.parts["hidden"]
    assert hidden.shape == (row["steps"], 64) and np.isfinite(hidden).all()
    assert np.abs(hidden[0] - hidden[-1]).max() > 1e-4  # the frames differ, so do the states
    src = replay_source(row, roots)
    np.testing.assert_allclose(feats.parts["action"], src.trace.actions, atol=1e-6)
    assert feats.x.shape == (row["steps"], 64 + 7)
    # a direct forward on the reset frame, pooled over the prompt, gives the first step's
    policy = load_policy(f"qwen_fast:{folder}")
    env = make_env(src.task, src.perturbation, seed=src.seed)
    try:
        frame = env.reset(seed=src.seed).rgb
    finally:
        env.close()
    x = torch.from_numpy(resize_frames(frame[None], policy.input_size))
    x = x.permute(0, 3, 1, 2).float() / 255
    inputs = policy.model_inputs(x, None, [policy.prompt_ids("instruction", src.trace.instruction)])
    with torch.no_grad():
        last = policy.model(**inputs, output_hidden_states=True).hidden_states[-1][0]
    np.testing.assert_allclose(hidden[0], last.mean(0).numpy(), atol=1e-4)
    # the spread under noise works through its chunk (predict_chunk), a few steps here
    ep = forecast_features.render(row, [*roots, tmp_path])
    short = replace(ep, frames=ep.frames[:3], actions=ep.actions[:2], states=ep.states[:3])
    spread = forecast_features.action_spread(policy, short,
                                             forecast_features.ConsistencyConfig(k=2), "u")
    assert spread.shape == (2, 7) and np.isfinite(spread).all()


def test_a_black_box_gets_the_action_only_features(fixture_rows, tmp_path, monkeypatch):
    rows, _, roots = fixture_rows
    row = _as_policy(next(r for r in rows if r["id"] == 4), "remote:ws://127.0.0.1:9?execute=4")
    source = feature_source(row, roots)
    assert source.kind == "served" and not source.note  # asked once the run reads it

    def no_render(*args, **kwargs):
        raise AssertionError("a black box's episode was rendered")

    monkeypatch.setattr(forecast_features, "compute", no_render)
    notes: list[str] = []
    cache = forecast_features.FeatureCache(tmp_path)
    both, skipped = store_features([row, row], roots, cache, progress=False, notes=notes,
                                   consistency=forecast_features.ConsistencyConfig())
    feats = both[0]
    assert skipped == [] and len(both) == 2 and len(notes) == 1  # said once
    assert "did not answer" in notes[0] and "action-only" in notes[0]  # nothing listens there
    assert feats.part_names == ["action", "action_stats"] and CONSISTENCY not in feats.parts
    actions = replay_source(row, roots).trace.actions
    np.testing.assert_allclose(feats.parts["action"], actions, atol=1e-6)
    stats = feats.parts["action_stats"]
    assert stats.shape == (row["steps"], 14)
    np.testing.assert_allclose(stats[3, :7], actions[3] - actions[2], atol=1e-6)
    np.testing.assert_allclose(stats[10, 7:], actions[6:11].std(0), atol=1e-6)
    assert (stats[0] == 0).all()  # one action: no change, no spread


def test_a_served_policys_features_are_its_replies(fixture_rows, feature_cache, tmp_path):
    """`tap serve` of the fixture Stage 2 sends f_theta's readout with each reply: a stored
    episode run through that server gets it as its step vector, equal to the readout the
    native path computes from the same checkpoint on the same restored frames; a server that
    sends no features is read from its actions, and said so."""
    from tap_core.policies import NativePolicy
    from tap_core.policies.serve import serving
    from tests.features.test_served_dictionary import Plain

    rows, _, roots = fixture_rows
    native_row = next(r for r in rows if r["id"] == 4)  # tap_stage2's
    native = NativePolicy.from_checkpoint(FIXTURES / native_row["checkpoint"])
    cache = forecast_features.FeatureCache(tmp_path)
    with serving(native) as url:
        row = _as_policy(native_row, f"remote:{url}")
        notes: list[str] = []
        (feats,), skipped = store_features([row], roots, cache, progress=False, notes=notes)
    assert skipped == [] and len(notes) == 1 and "serves" in notes[0]
    assert feats.part_names == ["served", "action"]
    (reference,), _ = store_features([native_row], roots, feature_cache[0], progress=False)
    np.testing.assert_allclose(feats.parts["served"], reference.parts["readout"], atol=1e-5)
    np.testing.assert_allclose(feats.parts["action"], reference.parts["action"], atol=1e-6)
    with serving(Plain()) as url:
        row = _as_policy(native_row, f"remote:{url}")
        notes = []
        (feats,), _ = store_features([row], roots, cache, progress=False, notes=notes)
    assert feats.part_names == ["action", "action_stats"]
    assert "offers no features" in notes[0]
