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
