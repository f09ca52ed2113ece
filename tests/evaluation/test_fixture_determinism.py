"""The bundled fixtures still give the evaluation rows they store: re-running stored trials with
today's code reproduces outcome and length exactly and the final object poses to within 1 cm.

Not to the bit: the fixtures' pushes were simulated with the packages of their day, and a
pushed pumpkin amplifies last-bit float differences to millimetres (code before and after the
package layout change gives bit-identical poses to each other, with today's packages).
The fixtures were judged with each task's default rule (SIMPLER's own for its four tasks)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from tap_core.evaluation.rollout import make_agent, rollout
from tap_core.parallel import torch_threads
from tap_core.sim import Perturbation, make_env
from tap_core.store import LabelStore
from tap_core.workspace import FIXTURES

CASES = [  # (model, task, scenario): one stored trial each, short tasks and perturbed ones
    ("tap_stage2", "push_pumpkin_left", "standard"),
    ("standard_bc", "push_pumpkin_left", "distractors"),
    ("tap_stage2", "put_carrot_on_plate", "viewpoint"),
    ("standard_bc", "put_carrot_on_plate", "standard"),
    ("expert", "push_pumpkin_left", "initial_state"),
]


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    db = tmp_path_factory.mktemp("store") / "results.db"
    shutil.copy(FIXTURES / "results.db", db)  # read a copy: the fixtures stay untouched
    store = LabelStore(f"sqlite:///{db}")
    try:
        return store.results()
    finally:
        store.close()


@pytest.mark.parametrize("model,task,scenario", CASES)
def test_stored_trial_reproduces(stored, model, task, scenario):
    rows = stored[(stored.model == model) & (stored.task == task) & (stored.scenario == scenario)]
    row = rows.sort_values("seed").iloc[1]
    ckpt = row.checkpoint if row.checkpoint == "expert" else str(FIXTURES / row.checkpoint)
    env = make_env(task, Perturbation(**row["extras.perturbation"]), seed=int(row.seed))
    with torch_threads(1):  # as evaluation workers run: one thread fixes the float sums' order
        result = rollout(env, make_agent(ckpt), int(row.seed))
    assert (result.success, result.partial, len(result.actions)) == (
        bool(row.success), bool(row.partial), int(row.steps))
    stored_poses = row["extras.final_poses"]
    assert result.final_poses.keys() == stored_poses.keys()
    for name, pose in result.final_poses.items():
        assert np.allclose(pose, stored_poses[name], atol=0.01), name
