"""The task-irrelevant tasks: registered by importing tap_core.sim, none of them evaluated,
and each solved by its scripted expert (forward / back pushes move the pumpkin along x)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from tap_core.sim import OTHER_TASKS, TASKS, make_env, make_expert
from tap_core.sim.other_tasks import NEW_OTHER_TASKS

os.environ.setdefault("MUJOCO_GL", "egl")

EVALUATED = {"put_carrot_on_plate", "push_pumpkin_left", "put_spoon_on_towel",
             "stack_green_on_yellow", "put_eggplant_in_basket"}


def test_other_tasks_are_many_registered_and_never_evaluated() -> None:
    assert len(NEW_OTHER_TASKS) >= 8 and len(set(OTHER_TASKS)) == len(OTHER_TASKS)
    assert {"push_pumpkin_right", "lift_block", "put_carrot_in_basket"} <= set(OTHER_TASKS)
    assert set(OTHER_TASKS) <= set(TASKS) and not set(OTHER_TASKS) & EVALUATED
    combos = {(TASKS[t].source, getattr(TASKS[t], "destination", None),
               getattr(TASKS[t], "direction", None), getattr(TASKS[t], "axis", 1))
              for t in [*OTHER_TASKS, *EVALUATED]}
    assert len(combos) == len(OTHER_TASKS) + len(EVALUATED)  # each a new combination


def test_importing_the_sim_registers_them() -> None:
    code = ("import tap_core.sim as s; from tap_core.sim.tasks import TASKS; "
            "print(all(t in TASKS for t in s.OTHER_TASKS))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "True"


def _run_expert(task: str, seed: int):
    env = make_env(task, seed=seed, render_seg=False)
    obs = env.reset()
    start = env.object_pos(env.task.source)
    expert = make_expert(env, seed=seed)
    info = None
    for _ in range(env.max_steps):
        obs, info = env.step(expert.act(obs), render=False)
        if expert.finished:
            break
    end = env.object_pos(env.task.source)
    env.close()
    return info, end - start


@pytest.mark.parametrize("task,sign", [("push_pumpkin_forward", 1), ("push_pumpkin_back", -1)])
def test_pushes_along_x_move_the_pumpkin_out_past_the_named_edge(task, sign) -> None:
    for seed in (0, 1):
        info, moved = _run_expert(task, seed)
        assert info.success and info.diagnostics["pumpkin_out_fraction"] > 0.5
        assert sign * moved[0] > 0.1 and abs(moved[1]) < 0.05


def test_lifts_raise_the_new_sources() -> None:
    for task in ("lift_carrot", "lift_yellow_block"):
        info, moved = _run_expert(task, 0)
        assert info.success and moved[2] > 0.04
    assert np.isclose(TASKS["lift_carrot"].lift_height, 0.05)
