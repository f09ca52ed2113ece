"""The bundled fixtures still hold the episodes they store, on any machine: restoring a stored
trial's physics states gives its stored end-effector and object positions, and driving its
stored actions open loop through today's physics ends with the stored outcome, within the
centimetre that contact grows another CPU's rounding into (TAP_PHYSICS_JITTER shows it here:
over 20 jitter sizes these five episodes drifted up to 11 mm and always kept their outcome,
docs/development.md), and within a tenth of a millimetre over the free motion before contact.

Closed-loop reproduction is not asserted: the policy sees rendered frames, and another CPU's
software rasteriser renders them differently by a few 1e-4 of action, which contact turns into
millimetres (the fixtures' traces were recorded with `tap traces`; docs/fixtures.md)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from tap_core.evaluation.replay.checks import WARN_M
from tap_core.evaluation.replay.simulation import with_states
from tap_core.evaluation.replay.source import replay_source
from tap_core.sim import Perturbation, make_env
from tap_core.store import LabelStore
from tap_core.workspace import FIXTURES

# A trace's positions are read after mj_step, which leaves them at the last substep's start;
# a restored state's are its own: one substep of motion apart while the arm moves.
LAG_M = WARN_M
CHAOS_M = 0.03  # open loop: what another CPU's rounding grows into, with room (see above)
FREE_STEPS = 5  # steps of free motion before the first contact in every case below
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
        rows = store.results()
        return {case: store.episode(int(_row(rows, *case).id)) for case in CASES}
    finally:
        store.close()


def _row(rows, model, task, scenario):
    picked = rows[(rows.model == model) & (rows.task == task) & (rows.scenario == scenario)]
    return picked.sort_values("seed").iloc[1]


@pytest.mark.parametrize("case", CASES)
def test_restored_states_give_the_stored_positions(stored, case):
    src = replay_source(stored[case], [FIXTURES])
    env = make_env(src.task, Perturbation(**stored[case]["extras"]["perturbation"]),
                   seed=src.seed)
    try:
        env.reset(seed=src.seed)
        for t in (0, src.trace.num_steps // 2, src.trace.num_steps):
            env.restore(src.trace.states[t], render=False)
            np.testing.assert_allclose(env.ee_pos(), src.trace.ee_pos[t], atol=LAG_M)
            for name, pos in src.trace.object_pos.items():
                np.testing.assert_allclose(env.object_pos(name), pos[t], atol=LAG_M)
        # at the end the objects have (nearly) come to rest: the stored final poses to 10 µm
        for name, pos in src.trace.object_pos.items():
            np.testing.assert_allclose(env.object_pos(name), pos[-1], atol=1e-5)
    finally:
        env.close()


@pytest.mark.parametrize("case", CASES)
def test_stored_actions_driven_open_loop_stay_on_the_trace(stored, case):
    src = replay_source(stored[case], [FIXTURES])
    driven, deviation, success, partial = with_states(src)
    assert deviation < CHAOS_M, f"{1e3 * deviation:.3g} mm"
    free = slice(0, FREE_STEPS + 1)
    np.testing.assert_allclose(driven.ee_pos[free], src.trace.ee_pos[free], atol=1e-4)
    assert (success, partial) == (bool(stored[case]["success"]), bool(stored[case]["partial"]))
    assert src.trace.num_steps == stored[case]["steps"]
