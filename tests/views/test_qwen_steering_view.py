"""The pages' dictionaries of other policies (tap_core.views.features): a tiny `qwen_fast:`
policy's `hidden` dictionary is matched to the policy by its folder's fingerprint (not by a
name), steered beside itself unsteered from one state with the Δ table, and read on a frame
(the Attention page's column, not spatial); a served policy's `served` dictionary is matched
and named with why it is not steered, in one line."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from tap_core.errors import ConfigError
from tap_core.features import hidden
from tap_core.features.pipeline import Recipe, train_models
from tap_core.features.readers import SERVED, NotSteerable
from tap_core.features.report import dictionary, tables
from tap_core.policies import NativePolicy, load_policy
from tap_core.policies.serve import serving
from tap_core.policies.tiny import write_tiny_qwen
from tap_core.views import features as fviews
from tests.evaluation.test_robustness import tiny_checkpoint
from tests.features.test_pipeline import episode

EPISODES = [episode(i, steps=6) for i in range(4)]
TASK = "lift_block"


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    """(folder of dictionaries of a tiny Qwen and of a served native policy, the Qwen's
    folder, the server's spec); the server is up for the module."""
    root = tmp_path_factory.mktemp("qwen_view")
    vla = write_tiny_qwen(root / "tap-tiny", seed=0)
    native = NativePolicy.from_checkpoint(tiny_checkpoint(root / "bc", seed=2))
    recipe = Recipe(ks=(8,), expansion=2, steps=60, max_rows=2000)
    with serving(native) as url:
        served = f"remote:{url}?name=srv"
        train_models({"tiny": f"qwen_fast:{vla}?name=tiny", "srv": served}, EPISODES,
                     root / "dicts", recipe, progress=False)
        yield root / "dicts", vla, served


def test_a_qwen_policy_is_matched_by_its_folder_not_its_name(learned, tmp_path):
    folder, vla, _ = learned
    model, why = fviews.steering_target(f"qwen_fast:{vla}", folder)
    assert model == "tiny" and "the dictionaries of tiny" in why
    # the name and device it is run under change nothing it computes: the same dictionaries
    assert fviews.steering_target(f"qwen_fast:{vla}?name=mine&device=cpu", folder)[0] == "tiny"
    # another model (other weights) under the same name is not matched
    other = write_tiny_qwen(tmp_path / "tap-tiny", seed=1)
    model, why = fviews.steering_target(f"qwen_fast:{other}?name=tiny", folder)
    assert model is None and "no dictionary" in why and "\n" not in why
    # an option that changes what it computes (its input size) is another policy
    assert fviews.steering_target(f"qwen_fast:{vla}?size=112", folder)[0] is None
    # the same weights with one file changed are another policy
    copy = shutil.copytree(vla, tmp_path / "edited")
    (copy / "generation_config.json").write_text("{}")
    assert fviews.steering_target(f"qwen_fast:{copy}", folder)[0] is None
    assert "no model folder here" in fviews.steering_target(f"qwen_fast:{tmp_path}/gone",
                                                            folder)[1]
    assert fviews.steering_refusal(f"qwen_fast:{vla}") is None


def test_a_qwen_feature_steered_beside_unsteered_from_one_state(learned, monkeypatch):
    folder, vla, _ = learned
    # the page's loaded copy acts (the agent cache), not a second copy of a large VLA
    monkeypatch.setattr(fviews, "policy_of", lambda *_: pytest.fail("loaded a second copy"))
    _, feats = tables(folder)
    live = feats[(feats.model == "tiny") & (feats.fires > 0)].sort_values("typical")
    feature = int(live.feature.iloc[-1])  # the strongest: 40 x it moves the FAST tokens
    run = fviews.steered_side_by_side(folder, "tiny", hidden.HIDDEN, feature, TASK, 1000,
                                      alpha=40.0, policy=f"qwen_fast:{vla}", max_steps=3)
    assert run.intervention == f"hidden#{feature} +40"
    assert list(run.measures.run) == ["unsteered", run.intervention]
    assert list(run.measures.steps) == [3, 3]
    np.testing.assert_array_equal(run.first_frames[0], run.first_frames[1])  # one state
    assert list(run.delta.quantity) == list(fviews.DELTAS.values())
    delta = run.delta.set_index("quantity")
    speed = delta.loc[fviews.DELTAS["ee_speed"]]
    assert speed.delta == pytest.approx(speed.steered - speed.unsteered)
    actions = run.measures[[c for c in run.measures if c.startswith("a_")]].to_numpy()
    assert np.abs(actions[1] - actions[0]).max() > 1e-4  # the steered run acted otherwise
    zero = fviews.steered_side_by_side(folder, "tiny", hidden.HIDDEN, feature, TASK, 1000,
                                       alpha=0.0, policy=f"qwen_fast:{vla}", max_steps=3)
    same = zero.delta.set_index("quantity").drop(fviews.DELTAS["direction"])
    assert (same.delta == 0).all()  # alpha 0: the same run twice
    with pytest.raises(ConfigError, match="not the policy the dictionaries of tiny"):
        fviews.steered_side_by_side(folder, "tiny", hidden.HIDDEN, feature, TASK, 1000,
                                    policy=f"qwen_fast:{vla}?size=112", max_steps=1)


def test_a_qwen_feature_on_a_frame_is_its_activation_no_map(learned):
    folder, vla, _ = learned
    feature = int(fviews.feature_table(folder, "tiny", hidden.HIDDEN).feature.iloc[0])
    frames = EPISODES[1].frames[:3]
    got = fviews.feature_on_frame(folder, "tiny", hidden.HIDDEN, feature, frames, 1,
                                  EPISODES[1].instruction)
    assert got.map is None and got.typical > 0
    policy = load_policy(f"qwen_fast:{vla}")
    sae, _ = dictionary(folder, "tiny", hidden.HIDDEN)
    rows = hidden.frames_hidden(policy, frames[1:3], EPISODES[1].instruction)
    with torch.no_grad():
        want = sae.encode(torch.from_numpy(rows))[0, feature]
    assert got.activation == pytest.approx(float(want), abs=1e-4)
    with pytest.raises(ConfigError, match="not spatial"):
        fviews.feature_maps(folder, "tiny", hidden.HIDDEN, feature, frames, "x")


def test_a_served_policy_is_matched_and_named_not_steered(learned):
    folder, _, served = learned
    model, why = fviews.steering_target(served, folder)
    assert model == "srv" and fviews.choices(folder)["srv"] == [SERVED]
    note = fviews.steering_refusal(served)
    assert isinstance(note, NotSteerable) and "\n" not in str(note)
    assert "its weights are in another process" in str(note)
    feature = int(fviews.feature_table(folder, "srv", SERVED).feature.iloc[0])
    with pytest.raises(NotSteerable, match="weights are in another process"):
        fviews.steered_side_by_side(folder, "srv", SERVED, feature, TASK, 1000,
                                    policy=served, max_steps=1)
    with pytest.raises(NotSteerable):  # nor from the dictionary alone: refused before reached
        fviews.steered_side_by_side(folder, "srv", SERVED, feature, TASK, 1000, max_steps=1)
    with pytest.raises(NotSteerable):  # the Attention page's column: named, no server queried
        fviews.feature_on_frame(folder, "srv", SERVED, feature, EPISODES[0].frames[:2], 0, "x")
