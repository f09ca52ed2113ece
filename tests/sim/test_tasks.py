"""Task registry, layouts and the success detectors on constructed states."""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pytest

from tap_core.sim import TASKS, make_env
from tap_core.sim.objects import ALL_OBJECTS, TASK_OBJECTS
from tap_core.sim.tasks import out_fraction

PAPER_TASKS = {"put_carrot_on_plate": 60, "push_pumpkin_left": 60, "put_spoon_on_towel": 60,
               "stack_green_on_yellow": 60, "put_eggplant_in_basket": 120}


def test_registry_holds_paper_and_task_irrelevant_tasks() -> None:
    for name, steps in PAPER_TASKS.items():
        assert TASKS[name].max_steps == steps
    extra = set(TASKS) - set(PAPER_TASKS)
    assert len(extra) >= 2 and {"push_pumpkin_right", "lift_block"} <= extra
    for cls in TASKS.values():
        assert len(cls.instructions) >= 3 and len(set(cls.instructions)) == len(cls.instructions)
    assert TASKS["put_carrot_on_plate"].instructions[0] == "put the carrot on the plate"
    assert TASKS["push_pumpkin_left"].instructions[0] == "push the pumpkin to the left"


@pytest.mark.parametrize("task", sorted(TASKS))
def test_layouts_are_collision_free_and_hold_other_task_objects(task: str) -> None:
    env = make_env(task, seed=0, image_size=32, render_seg=False)
    roles = env.roles
    assert list(roles.values()).count("target") == 1 and "other" in roles.values()
    for seed in range(4):
        env.reset(seed=seed)
        for a, b in itertools.combinations(roles, 2):
            gap = np.linalg.norm(env.object_pos(a)[:2] - env.object_pos(b)[:2])
            assert gap >= ALL_OBJECTS[a].footprint + ALL_OBJECTS[b].footprint
        for name in roles:  # resting on the table, not flung by an overlap
            assert env.object_pos(name)[2] == pytest.approx(ALL_OBJECTS[name].rest_z, abs=0.003)
    env.close()


def _place(env, poses: dict[str, tuple[float, float, float]], settle: int = 60) -> None:
    """Put objects at (x, y, z), park the others far away, let physics settle."""
    for i, name in enumerate(env.roles):
        if name not in poses:
            env.set_object_pose(name, (0.0, 0.6 + 0.15 * i, ALL_OBJECTS[name].rest_z))
    for name, pos in poses.items():
        env.set_object_pose(name, pos)
    mujoco.mj_step(env.model, env.data, nstep=settle)
    env.forward()


def test_carrot_resting_on_plate_succeeds_held_above_does_not() -> None:
    env = make_env("put_carrot_on_plate", seed=0, image_size=32, render_seg=False)
    env.reset()
    plate_z = TASK_OBJECTS["plate"].rest_z
    top = plate_z + TASK_OBJECTS["plate"].half_extents[2] + TASK_OBJECTS["carrot"].rest_z
    _place(env, {"plate": (0.32, 0.05, plate_z), "carrot": (0.33, 0.06, top + 0.001)})
    assert env.task.success(env)
    # held 1.5 cm above the plate, touching nothing: inside SIMPLER's 2 cm gap (its rule needs
    # no contact with the plate), the strict rule wants the carrot on it
    env.set_object_pose("carrot", (0.33, 0.06, top + 0.015))
    env.forward()
    assert env.task.success(env)
    env.task.success_rule = "strict"
    assert not env.task.success(env)
    env.task.success_rule = "simpler"
    # resting on the table beside the plate
    _place(env, {"plate": (0.32, 0.05, plate_z), "carrot": (0.32, -0.10, 0.014)})
    assert not env.task.success(env)
    env.close()


def test_stack_and_basket_rules() -> None:
    env = make_env("stack_green_on_yellow", seed=0, image_size=32, render_seg=False)
    env.reset()
    _place(env, {"yellow_block": (0.3, 0.0, 0.02), "green_block": (0.302, 0.0, 0.0565)})
    assert env.task.success(env)
    _place(env, {"yellow_block": (0.3, 0.0, 0.02), "green_block": (0.3, 0.08, 0.016)})
    assert not env.task.success(env)
    env = make_env("put_eggplant_in_basket", seed=0, image_size=32, render_seg=False)
    env.reset()
    _place(env, {"basket": (0.3, 0.0, 0.004), "eggplant": (0.3, 0.0, 0.03)})
    assert env.task.success(env)
    _place(env, {"basket": (0.3, 0.0, 0.004), "eggplant": (0.3, 0.12, 0.018)})
    assert not env.task.success(env)


def test_out_fraction_is_the_disc_area_beyond_the_edge() -> None:
    r = 0.03
    assert out_fraction(0.0, r, 0.15, 1.0) == 0.0
    assert out_fraction(0.15, r, 0.15, 1.0) == pytest.approx(0.5)
    assert out_fraction(0.2, r, 0.15, 1.0) == 1.0
    assert out_fraction(-0.16, r, -0.15, -1.0) > 0.5 > out_fraction(-0.14, r, -0.15, -1.0)
    samples = [out_fraction(y, r, 0.15, 1.0) for y in np.linspace(0.11, 0.19, 50)]
    assert np.all(np.diff(samples) >= 0)


def _centre_for_fraction(frac: float, r: float, edge: float) -> float:
    lo, hi = edge - r, edge + r
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if out_fraction(mid, r, edge, 1.0) < frac else (lo, mid)
    return (lo + hi) / 2


def test_pumpkin_49_percent_out_fails_51_percent_succeeds() -> None:
    env = make_env("push_pumpkin_left", seed=0, image_size=32, render_seg=False)
    env.reset()
    task, r = env.task, TASK_OBJECTS["pumpkin"].half_extents[0]
    for frac, expected in ((0.49, False), (0.51, True)):
        y = _centre_for_fraction(frac, r, task.edge)
        env.set_object_pose("pumpkin", (0.3, y, TASK_OBJECTS["pumpkin"].rest_z))
        env.forward()
        assert task.pumpkin_out_fraction(env) == pytest.approx(frac, abs=1e-3)
        assert task.success(env) is expected
    # moved 5 cm without the robot touching it: not a partial success
    env.reset(seed=1)
    env.set_object_pose("pumpkin", env.object_pos("pumpkin") + [0, 0.05, 0])
    env.forward()
    task.update_progress(env)
    assert not task.partial and task.success(env) is False
