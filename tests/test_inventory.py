"""What the Home page lists of a workspace's checkpoints, read from untrusted sidecars."""

from __future__ import annotations

import math

import pytest

from tap_core import inventory
from tap_core.workspace import FIXTURES


def test_the_stage1_fixture_lists_its_held_out_inverse_dynamics_beside_the_oracle():
    table = inventory.checkpoints(FIXTURES).set_index("checkpoint")
    text = table.loc["checkpoints/stage1.safetensors", inventory.ID_COLUMN]
    model, oracle = text.rstrip(")").split(" (")
    r2 = [float(v) for v in model.split("/")]
    ceiling = [float(v) for v in oracle.split("/")]
    assert len(r2) == len(ceiling) == 3
    assert all(m < c for m, c in zip(r2, ceiling, strict=True))  # under-trained, as measured
    assert table.loc["checkpoints/bc.safetensors", inventory.ID_COLUMN] == ""


@pytest.mark.parametrize("meta,text", [
    ({}, ""),
    ({"inverse_dynamics": "x"}, ""),
    ({"inverse_dynamics": {"dims": {"dx": {"r2": 0.5, "oracle_r2": 0.9}}}},
     "0.50/?/? (0.90/?/?)"),
    ({"inverse_dynamics": {"dims": {"dx": {"r2": "__import__('os')", "oracle_r2": True},
                                    "dy": {"r2": math.nan}, "dz": []}}}, "?/?/? (?/?/?)"),
])
def test_a_sidecars_inverse_dynamics_reads_as_numbers_or_question_marks(meta, text):
    assert inventory.inverse_dynamics_text(meta) == text


@pytest.mark.parametrize("prov,text", [
    ({"train_config": {"until_r2": 0.8}, "step": 16000, "stopped_by": "until_r2",
      "val_r2": {"dx": 0.81, "dy": 0.84, "dz": 0.8}},
     "R² 0.8: the rule, at step 16,000 (0.81/0.84/0.80)"),
    ({"train_config": {"until_r2": 0.8}, "step": 40000, "stopped_by": "steps",
      "val_r2": {"dx": 0.79, "dy": None, "dz": "__import__('os')"}},
     "R² 0.8: not met by the 40,000-step bound (0.79/?/?)"),
    ({"train_config": {"until_r2": "0.8"}, "step": True, "stopped_by": "x", "val_r2": []},
     "R² ?: ? (?/?/?)"),
    ({"train_config": {"until_r2": None}, "step": 5000}, ""),  # no rule: a fixed step count
    ({"train_config": "x"}, ""),
])
def test_a_stage1s_stopping_rule_reads_from_its_sidecar_as_numbers_or_question_marks(prov, text):
    assert inventory.stopping_rule_text({"provenance": prov}) == text
    assert inventory.stopping_rule_text({"provenance": "x"}) == ""


def test_a_stage1_without_the_rule_lists_its_fixed_step_count():
    stage1 = {"stage": "inverse_dynamics", "provenance": {"train_config": {}, "step": 5000}}
    assert inventory.stopping_rule_text(stage1) == "no R² rule: 5,000 steps"
    assert inventory.stopping_rule_text({**stage1, "provenance": "x"}) == "no R² rule: ? steps"
    assert inventory.stopping_rule_text({**stage1, "stage": "behavior_cloning"}) == ""

