"""Dictionaries of a `qwen_fast:` policy's `hidden` layer (its pooled last hidden state) on a
tiny, randomly initialised Qwen2.5-VL: trained and measured by `tap features train`'s pipeline,
read back, and steered: the hook moves the hidden state the LM head reads by exactly the
steering vector and changes the FAST actions, open loop and in closed loop in the sim, paired
against unsteered runs from the same seeds."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tap_core.data.episode import Episode
from tap_core.features import hidden
from tap_core.features.collect import frame_table, held_out
from tap_core.features.metrics import reconstruction
from tap_core.features.pipeline import Recipe, train_models
from tap_core.features.report import dictionary, report_markdown
from tap_core.features.steer import Intervention, SteeredAgent, paired, run
from tap_core.forecast.features import hidden_features
from tap_core.policies import load_policy
from tap_core.policies.tiny import write_tiny_qwen
from tests.features.test_pipeline import episode

EPISODES = [episode(i, steps=8) for i in range(6)]


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    folder = write_tiny_qwen(tmp_path_factory.mktemp("vla") / "tap-tiny", seed=0)
    return f"qwen_fast:{folder}?name=tiny"


@pytest.fixture(scope="module")
def trained(spec, tmp_path_factory):
    out = tmp_path_factory.mktemp("qwen_dicts")
    recipe = Recipe(ks=(8,), expansion=2, steps=150, max_rows=3000)
    recon, feats = train_models({"tiny": spec}, EPISODES, out, recipe, progress=False)
    return out, recon, feats


@pytest.fixture(scope="module")
def policy(spec):
    return load_policy(spec)


def test_a_tiny_qwen_dictionary_round_trips_with_a_measured_fve(trained, policy, spec):
    out, recon, feats = trained
    (row,) = recon.to_dict("records")
    assert row["layer"] == hidden.HIDDEN and row["d_in"] == 64 and row["n_features"] == 128
    assert row["action_from"] == "FAST generation" and row["kept"]
    assert np.isfinite(row["action_err"]) and row["mean_ablation_err"] > 0  # regenerated
    sae, meta = dictionary(out, "tiny", hidden.HIDDEN)
    assert meta["checkpoint"] == spec and sae.cfg.k == 8
    assert json.loads((out / "run.json").read_text())["layers"] == {"tiny": [hidden.HIDDEN]}
    # the held-out episodes' rows read again through the forecast's reader (the layer's one
    # owner): the saved dictionary's FVE on them is the table's, and beats the mean alone
    test = held_out(frame_table(EPISODES), 0.2, 0)
    x = np.concatenate([hidden_features(policy, Episode(e.frames, e.actions, np.zeros((9, 13)),
                                                        instruction=e.instruction))
                        for e in EPISODES])
    assert x.shape == (6 * 8, 64) and np.isfinite(x).all() and 0 < test.sum() < len(x)
    assert reconstruction(sae, x[test])["fve"] == pytest.approx(row["fve"], abs=1e-4)
    assert row["fve"] > 0.0
    assert len(feats) == 128 and "tiny: top features" in report_markdown(out, n=2)


def test_steering_moves_the_hidden_state_and_the_actions(trained, policy):
    out, _, feats = trained
    sae, _ = dictionary(out, "tiny", hidden.HIDDEN)
    live = feats[feats.fires > 0].sort_values("typical").iloc[-1]
    f, typical = int(live.feature), float(live.typical)
    ep = EPISODES[0]
    x, nxt, prompts = hidden.inputs(policy, ep.frames[:4], ep.instruction)
    base_rows, base_actions = hidden.generate(policy, x, nxt, prompts)
    big = Intervention(hidden.HIDDEN, f, "add", 40.0, typical)
    rows, actions = hidden.generate(policy, x, nxt, prompts, big.edit(sae))
    step = 40.0 * typical * sae.direction(f)
    torch.testing.assert_close(rows - base_rows, step.expand_as(rows), atol=1e-4, rtol=1e-4)
    assert (actions - base_actions).abs().max() > 1e-3  # the FAST tokens changed
    zero = Intervention(hidden.HIDDEN, f, "add", 0.0, typical)
    torch.testing.assert_close(hidden.generate(policy, x, nxt, prompts, zero.edit(sae))[1],
                               base_actions)
    # ablation removes the feature's share of each frame's row: z_f x its direction
    ablated, _ = hidden.generate(policy, x, nxt, prompts,
                                 Intervention(hidden.HIDDEN, f, "ablate").edit(sae))
    share = sae.encode(base_rows)[:, f:f + 1] * sae.direction(f)
    torch.testing.assert_close(base_rows - ablated, share, atol=1e-4, rtol=1e-4)

    # closed loop, from the same seeds as the unsteered runs (a few steps each)
    table = run(policy, {hidden.HIDDEN: sae}, [zero, big], ["push_pumpkin_left"], episodes=2,
                progress=False, max_steps=3)
    assert len(table) == 6 and set(table.condition) == {"none", zero.name, big.name}
    assert paired(table, zero.name, "a_dx")["delta"] == 0.0  # alpha 0 changes nothing
    moved = [abs(paired(table, big.name, f"a_{n}")["delta"]) for n in ("dx", "dy", "dz",
                                                                       "gripper")]
    assert max(moved) > 1e-4 and paired(table, big.name, "a_dx")["n"] == 2
    agent = SteeredAgent(policy, {hidden.HIDDEN: sae}, big)
    assert agent.reader.layers == (hidden.HIDDEN,)
