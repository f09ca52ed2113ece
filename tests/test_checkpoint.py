import json
import pickle
import struct

import pytest
import torch
from safetensors.torch import save_file

from tap_core import checkpoint
from tap_core.checkpoint import _looks_pickled
from tap_core.errors import CheckpointError
from tap_core.model import TapConfig, TapPolicy, Vocabulary


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(1)
    policy = TapPolicy(TapConfig())
    policy.set_vocabulary(Vocabulary.build(["push the pumpkin to the left"], 128))
    policy.action_low.copy_(torch.linspace(-0.05, -0.01, 7))
    policy.action_high.copy_(torch.linspace(0.01, 0.05, 7))
    policy.stage = "behavior_cloning"
    path = checkpoint.save(policy, tmp_path / "ckpt", {"seed": 3})
    return policy, path


def test_round_trip_identical_predictions(saved):
    policy, path = saved
    loaded = checkpoint.load(path)
    obs = torch.rand(2, 3, 128, 128)
    text = ["push the pumpkin left", "unseen words here"]
    with torch.no_grad():
        assert torch.equal(policy.eval().predict(obs, instruction=text),
                           loaded.predict(obs, instruction=text))
        assert torch.equal(policy.predict(obs, next_obs=obs), loaded.predict(obs, next_obs=obs))
    assert loaded.stage == "behavior_cloning"
    assert loaded.vocab.words == policy.vocab.words
    assert loaded.provenance == {"seed": 3}
    assert checkpoint.load(path.with_suffix(".json")).stage == "behavior_cloning"


def test_loading_a_missing_checkpoint_names_it(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        checkpoint.load(tmp_path / "nope.safetensors")


def test_a_truncated_checkpoint_is_refused_as_truncated(saved):
    _, path = saved
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        checkpoint.load(path)


def test_truncated_without_checksum_still_clear(saved):
    _, path = saved
    meta_path = path.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    meta.pop("weights_sha256")
    meta_path.write_text(json.dumps(meta))
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="not a readable safetensors"):
        checkpoint.load(path)


def test_a_pickled_checkpoint_is_never_unpickled_even_under_a_safetensors_name(tmp_path):
    bad = tmp_path / "model.pt"
    torch.save({"x": torch.ones(1)}, bad)
    with pytest.raises(CheckpointError, match="never unpickled"):
        checkpoint.load(bad)
    disguised = tmp_path / "model.safetensors"
    disguised.write_bytes(bad.read_bytes())
    with pytest.raises(CheckpointError, match="never unpickled"):
        checkpoint.load(disguised)


def test_other_config_refused(saved):
    _, path = saved
    with pytest.raises(CheckpointError, match="d_model"):
        checkpoint.load(path, config=TapConfig(d_model=32, n_heads=4))


def test_weights_of_another_config(saved, tmp_path):
    _, path = saved
    other = checkpoint.save(TapPolicy(TapConfig(d_model=32)), tmp_path / "other")
    path.write_bytes(other.read_bytes())  # weights no longer fit the sidecar's config
    meta_path = path.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    meta.pop("weights_sha256")
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="does not fit its config"):
        checkpoint.load(path)


def test_a_safetensors_header_length_starting_with_0x80_is_not_taken_for_a_pickle(tmp_path):
    path = tmp_path / "w.safetensors"
    for pad in range(256):  # find a header whose length's low byte is 0x80 (pickle's PROTO)
        save_file({"w": torch.zeros(2)}, str(path), metadata={"pad": "x" * pad})
        if path.read_bytes()[0] == 0x80:
            break
    assert struct.unpack("<Q", path.read_bytes()[:8])[0] % 256 == 0x80
    assert not _looks_pickled(path)
    pickled = tmp_path / "p.safetensors"
    pickled.write_bytes(pickle.dumps({"w": 1}, protocol=4))
    assert _looks_pickled(pickled)


def test_a_checkpoint_saved_before_film_existed_loads_as_a_model_without_film(tmp_path):
    old = TapPolicy(TapConfig(film=False))
    path = checkpoint.save(old, tmp_path / "old")
    sidecar = path.with_suffix(".json")
    meta = json.loads(sidecar.read_text())
    del meta["config"]["film"]  # what a sidecar written before FiLM holds
    sidecar.write_text(json.dumps(meta))
    loaded = checkpoint.load(path)
    assert loaded.cfg.film is False and loaded.psi.film is None
    obs = torch.rand(1, 3, 128, 128)
    ids = loaded.encode_instruction(["put the carrot"])
    assert torch.equal(loaded(obs, instruction_ids=ids), old.eval()(obs, instruction_ids=ids))


@pytest.mark.parametrize("change", [
    {"image_size": 100_000}, {"d_model": 8192}, {"n_layers": "2"}, {"film": "yes"},
    {"encoder_channels": [32] * 50}, {"dropout": True}, {"vocab_size": 10**9},
    {"d_model": 4096, "n_heads": 64, "n_layers": 64},  # fits each bound, not the memory limit
])
def test_a_sidecar_asking_for_an_absurd_model_is_refused_before_allocating(saved, change):
    _, path = saved
    meta_path = path.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    meta["config"].update(change)
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="is not a TapConfig: TapConfig"):
        checkpoint.load(path)


def test_an_action_range_that_is_not_finite_is_refused(saved, tmp_path):
    policy, _ = saved
    policy.action_high[0] = float("inf")
    path = checkpoint.save(policy, tmp_path / "inf")
    with pytest.raises(CheckpointError, match="action range is not finite"):
        checkpoint.load(path)


@pytest.mark.parametrize("text", ["[1, 2, 3]", '{"format": "tap-checkpoint", "version": null}',
                                  "[" * 100_000 + "]" * 100_000, '{"format": "tap'])
def test_a_malformed_sidecar_is_a_checkpoint_error_and_is_not_listed(saved, text):
    _, path = saved
    path.with_suffix(".json").write_text(text)
    with pytest.raises(CheckpointError):
        checkpoint.read_sidecar(path)
    assert checkpoint.find_checkpoints(path.parent) == []


def test_weights_that_hold_nan_are_refused_by_name(saved, tmp_path):
    """`tap probe x=<such a checkpoint>` ended in scikit-learn's ValueError; it is refused at
    load, naming the weights."""
    policy, _ = saved
    with torch.no_grad():
        next(iter(policy.parameters())).view(-1)[0] = float("nan")
    path = checkpoint.save(policy, tmp_path / "nan")
    with pytest.raises(CheckpointError, match=r"weights \[.*\] hold NaN or infinity"):
        checkpoint.load(path)
