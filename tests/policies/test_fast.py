"""FAST action tokens with scipy + tokenizers: fit, encode, decode, folder layout, norm stats."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.fft import dct

from tap_core.errors import ConfigError
from tap_core.policies.fast import (
    ActionDecodeError,
    FastTokenizer,
    load_norm_stats,
    unnormalize,
)
from tap_core.policies.tiny import sim_like_actions, tiny_norm_stats


@pytest.fixture(scope="module")
def fast():
    actions = sim_like_actions(400, seed=0)
    return FastTokenizer.fit([a[None] for a in actions], scale=10.0, vocab_size=400,
                             time_horizon=1, action_dim=7)


def test_fit_matches_fast_conventions(fast):
    assert (fast.time_horizon, fast.action_dim, fast.scale) == (1, 7, 10.0)
    assert fast.min_token == -10  # sim actions reach -1: round(-1 * 10)
    # BPE merged frequent coefficient pairs: the gripper's +-1 after an arm value, say
    assert fast.bpe.get_vocab_size() > 21


def test_round_trip_within_quantisation(fast):
    for a in sim_like_actions(50, seed=3):
        ids = fast.encode(a[None])
        assert len(ids) <= 7
        back = fast.decode(ids)
        assert back.shape == (1, 7)
        np.testing.assert_allclose(back[0], np.round(a * 10) / 10, atol=1e-12)


def test_known_tokens_decode_to_a_known_action(fast):
    """Each coefficient spelled by its own single-character token: ids known, action known."""
    want = np.array([0.3, -0.2, 0.0, 0.1, -0.5, 0.7, 1.0])
    coeffs = np.round(want * 10).astype(int) - fast.min_token  # characters 0..20
    ids = [fast.bpe.encode(chr(c)).ids[0] for c in coeffs]
    assert len(set(ids)) == len(set(coeffs.tolist()))
    np.testing.assert_allclose(fast.decode(ids), want[None], atol=1e-12)
    batch = fast.decode([ids, ids])
    assert batch.shape == (2, 1, 7)


def test_chunks_use_the_dct_along_time():
    rng = np.random.default_rng(0)
    chunks = [np.clip(np.cumsum(rng.normal(0, 0.1, (5, 3)), axis=0), -1, 1) for _ in range(60)]
    fast = FastTokenizer.fit(chunks, scale=20.0, vocab_size=600)
    assert (fast.time_horizon, fast.action_dim) == (5, 3)
    chunk = chunks[7]
    back = fast.decode(fast.encode(chunk))
    want = np.round(dct(chunk, axis=0, norm="ortho") * 20) / 20
    from scipy.fft import idct
    np.testing.assert_allclose(back, idct(want, axis=0, norm="ortho"), atol=1e-12)
    # a DC-only string is a constant chunk: c0 / scale / sqrt(T) (c0 from a real chunk, so
    # its characters are in the fitted alphabet)
    dc = np.zeros((5, 3))
    dc[0] = np.round(dct(chunk, axis=0, norm="ortho")[0] * 20)
    text = "".join(chr(int(c) - fast.min_token) for c in dc.ravel())
    np.testing.assert_allclose(fast.decode(fast.bpe.encode(text).ids),
                               np.tile(dc[0] / 20 / np.sqrt(5), (5, 1)), atol=1e-12)
    # a coefficient the BPE never saw would be dropped silently by FAST; encode refuses it
    with pytest.raises(ActionDecodeError, match="outside"):
        fast.encode(np.full((5, 3), 40.0))


def test_wrong_length_strict_and_lenient(fast):
    ids = fast.encode(np.zeros((1, 7)))
    with pytest.raises(ActionDecodeError, match="expected time_horizon x action_dim"):
        fast.decode(ids[:-1])
    res = fast.decode_one(ids[:-1], strict=False)
    assert not res.ok and (res.actions == 0).all() and res.actions.shape == (1, 7)
    assert fast.n_coefficients(ids) == 7


def test_folder_layout_round_trip(fast, tmp_path):
    fast.save(tmp_path / "fast")
    cfg = json.loads((tmp_path / "fast" / "processor_config.json").read_text())
    assert cfg["processor_class"] == "UniversalActionProcessor"
    assert {"scale", "min_token", "vocab_size", "time_horizon", "action_dim"} <= set(cfg)
    # the hub folder may leave the chunk shape null: NORA / TAP set 1 x 7 at load time
    cfg.update(time_horizon=None, action_dim=None)
    (tmp_path / "fast" / "processor_config.json").write_text(json.dumps(cfg))
    with pytest.raises(ConfigError, match="time_horizon"):
        FastTokenizer.load(tmp_path / "fast")
    again = FastTokenizer.load(tmp_path / "fast", time_horizon=1, action_dim=7)
    a = sim_like_actions(5, seed=9)[2][None]
    assert again.encode(a) == fast.encode(a)
    with pytest.raises(ConfigError, match="tokenizer.json"):
        FastTokenizer.load(tmp_path)


def test_norm_stats_and_unnormalize(tmp_path):
    path = tmp_path / "norm_stats.json"
    path.write_text(json.dumps({**tiny_norm_stats(), "other": {"action": {"q01": [0], "q99": [1]}}}))
    q01, q99 = load_norm_stats(path, "bridge_orig")
    np.testing.assert_allclose(unnormalize(-np.ones(7), q01, q99), q01)
    np.testing.assert_allclose(unnormalize(np.ones(7), q01, q99), q99)
    assert unnormalize(np.zeros(7), q01, q99)[6] == pytest.approx(0.5)  # gripper: 0 .. 1
    with pytest.raises(ConfigError, match="allowed: bridge_orig, other"):
        load_norm_stats(path, "fractal")
    with pytest.raises(ConfigError, match="several datasets"):
        load_norm_stats(path, None)
