"""SIMPLER's on-target rule against the strict one, on constructed states where they differ.

The states are set with the env's own API (set_object_pose + forward) and not settled, so each
test pins an exact geometry; `_lower_onto` finds the first contact by descending in 0.5 mm
steps."""

from __future__ import annotations

import numpy as np
import pytest

from tap_core.errors import SimError
from tap_core.evaluation.protocol import SIMPLER_TASKS
from tap_core.sim import TASKS, make_env
from tap_core.sim.objects import ALL_OBJECTS, TASK_OBJECTS
from tap_core.sim.tasks import PickPlaceTask


def _env(task: str):
    env = make_env(task, seed=0, image_size=32, render_seg=False)
    env.reset()
    for i, name in enumerate(env.roles):  # everything parked apart, far from the work area
        env.set_object_pose(name, (0.0, 0.6 + 0.15 * i, ALL_OBJECTS[name].rest_z))
    env.forward()
    return env


def _lower_onto(env, mover: str, target: str, xy, yaw: float = 0.0) -> float:
    """Put `mover` at `xy`, as low as it goes while touching `target` (first contact from
    above); returns its z."""
    z = env.object_pos(target)[2] + 0.15
    while z > 0:
        env.set_object_pose(mover, (*xy, z), yaw)
        env.forward()
        if target in env.contacts[mover]:
            return z
        z -= 0.0005
    raise AssertionError(f"{mover} never touched {target}")


def _rules(env) -> dict[str, bool]:
    """Each rule's answer on the env's current state."""
    out = {}
    for rule in ("simpler", "strict"):
        env.task.success_rule = rule
        out[rule] = env.task.success(env)
    return out


def test_simpler_tasks_default_to_simpler_rule_others_keep_strict() -> None:
    for name, cls in TASKS.items():
        if issubclass(cls, PickPlaceTask):
            assert cls.success_rule == ("simpler" if name in SIMPLER_TASKS else "strict"), name
    rng = np.random.default_rng(0)
    assert TASKS["put_carrot_on_plate"](rng, success_rule="strict").success_rule == "strict"
    with pytest.raises(SimError, match="success_rule 'loose' is not one of simpler, strict"):
        TASKS["put_carrot_on_plate"](rng, success_rule="loose")


def test_offset_inside_half_diagonal_outside_box_only_simpler_succeeds() -> None:
    env = _env("put_carrot_on_plate")
    plate = TASK_OBJECTS["plate"].half_extents
    env.set_object_pose("plate", (0.30, 0.0, TASK_OBJECTS["plate"].rest_z))
    env.forward()
    # x offset past the plate's half-extent + 3 mm, xy norm inside its half-diagonal + 3 mm
    dx, dy = plate[0] + 0.008, 0.03
    assert dx > plate[0] + 0.003 and np.hypot(dx, dy) < np.hypot(*plate[:2]) + 0.003
    _lower_onto(env, "carrot", "plate", (0.30 + dx, dy))
    assert env.contacts["carrot"] == {"plate"}
    assert _rules(env) == {"simpler": True, "strict": False}
    # past the half-diagonal + 3 mm: neither
    env.set_object_pose("plate", (0.30, 0.0, TASK_OBJECTS["plate"].rest_z))
    _lower_onto(env, "carrot", "plate", (0.30 + np.hypot(*plate[:2]) + 0.005, 0.0))
    assert np.linalg.norm(env.object_pos("carrot")[:2] - [0.30, 0.0]) > np.hypot(*plate[:2]) + 0.003
    assert _rules(env) == {"simpler": False, "strict": False}
    env.close()


def test_simpler_needs_no_contact_with_the_target_but_keeps_the_gap() -> None:
    env = _env("put_carrot_on_plate")
    env.set_object_pose("plate", (0.30, 0.0, TASK_OBJECTS["plate"].rest_z))
    z = _lower_onto(env, "carrot", "plate", (0.31, 0.01))
    assert _rules(env) == {"simpler": True, "strict": True}
    env.set_object_pose("carrot", (0.31, 0.01, z + 0.015), 0.0)  # held 1.5 cm above, no contact
    env.forward()
    assert env.contacts["carrot"] == set()
    assert _rules(env) == {"simpler": True, "strict": False}
    env.set_object_pose("carrot", (0.31, 0.01, z + 0.025), 0.0)  # past SIMPLER's 2 cm gap
    env.forward()
    assert _rules(env) == {"simpler": False, "strict": False}
    env.close()


def test_third_object_touching_the_source() -> None:
    # carrot (SIMPLER requires it completely on the target): both rules refuse
    env = _env("put_carrot_on_plate")
    env.set_object_pose("plate", (0.30, 0.0, TASK_OBJECTS["plate"].rest_z))
    _lower_onto(env, "carrot", "plate", (0.30, 0.0))
    _lower_onto(env, "spoon", "carrot", (0.30, 0.0))
    assert "spoon" in env.contacts["carrot"] and "plate" in env.contacts["carrot"]
    assert _rules(env) == {"simpler": False, "strict": False}
    env.close()
    # spoon on towel (SIMPLER skips the contact test there): only SIMPLER succeeds
    env = _env("put_spoon_on_towel")
    env.set_object_pose("towel", (0.30, 0.0, TASK_OBJECTS["towel"].rest_z))
    _lower_onto(env, "spoon", "towel", (0.30, 0.0))
    _lower_onto(env, "carrot", "spoon", (0.30, 0.0))
    assert "carrot" in env.contacts["spoon"]
    assert _rules(env) == {"simpler": True, "strict": False}
    env.close()


def test_a_bad_rule_set_on_a_built_env_is_refused() -> None:
    env = _env("stack_green_on_yellow")
    env.task.success_rule = "nearby"
    with pytest.raises(SimError, match="'stack_green_on_yellow'.*one of simpler, strict"):
        env.task.success(env)
    env.close()
