"""The grounding score: where a trace's first move and lowest point went, on known paths."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tap_core.data.trace import Trace
from tap_core.evaluation.grounding import (
    FIRST_MOVE_M,
    grounding_markdown,
    grounding_of,
    grounding_paired,
    grounding_table,
)
from tap_core.sim import SHARED_SCENE, SHARED_SCENE_TASKS, TASKS, make_env

OBJECTS = {"carrot": (0.30, 0.10), "spoon": (0.30, -0.10), "plate": (0.40, 0.0)}


def _trace(path, roles=None) -> Trace:
    """A trace whose end-effector follows `path` (T+1, 3) over still objects."""
    path = np.asarray(path, dtype=np.float64)
    n = len(path)
    objects = {k: np.tile([x, y, 0.02], (n, 1)) for k, (x, y) in OBJECTS.items()}
    roles = roles or {"carrot": "target", "spoon": "other", "plate": "other"}
    return Trace(t=np.arange(n) * 0.2, ee_pos=path, gripper_opening=np.zeros(n),
                 gripper_cmd=np.zeros(n - 1), object_pos=objects,
                 finger_contacts={k: np.zeros((n, 2), bool) for k in objects}, roles=roles)


def _towards(goal, start=(0.2, 0.0, 0.2), steps=10, low=0.03):
    """From `start` straight over `goal`, descending to `low` at the end."""
    s, g = np.asarray(start), np.array([*goal, low])
    return [s + (g - s) * k / steps for k in range(steps + 1)]


def test_a_path_to_the_named_object_scores_it_and_a_path_to_another_names_that_one():
    to_carrot = grounding_of(_trace(_towards(OBJECTS["carrot"])))
    assert to_carrot == {"named": "carrot", "first_move": "carrot", "lowest": "carrot"}
    to_spoon = grounding_of(_trace(_towards(OBJECTS["spoon"])))
    assert to_spoon == {"named": "carrot", "first_move": "spoon", "lowest": "spoon"}


def test_first_move_and_lowest_point_are_read_separately():
    """Heads for the spoon, then goes down at the carrot: the first move is the spoon's."""
    path = _towards(OBJECTS["spoon"], steps=5, low=0.15)[:4] + _towards(
        OBJECTS["carrot"], start=(0.26, -0.06, 0.16), steps=5)
    g = grounding_of(_trace(path))
    assert g["first_move"] == "spoon" and g["lowest"] == "carrot"


def test_an_arm_that_never_moves_far_enough_has_no_first_move_and_distractors_are_no_candidates():
    still = [(0.2, 0.0, 0.2), (0.2 + FIRST_MOVE_M / 2, 0.0, 0.19)]
    assert grounding_of(_trace(still))["first_move"] is None
    roles = {"carrot": "target", "spoon": "distractor", "plate": "other"}
    g = grounding_of(_trace(_towards(OBJECTS["spoon"]), roles))
    assert "spoon" not in (g["first_move"], g["lowest"])


def test_the_table_counts_each_model_and_task_and_both_together():
    rows = pd.DataFrame({
        "model": ["a"] * 4, "task": ["t1", "t1", "t2", "t2"], "success": [1, 0, 0, 0],
        "first_move_named": [True, True, False, True], "lowest_named": [True, False, False, False],
        "lowest_on_pair": [True, True, False, True]})
    table = grounding_table(rows).set_index("task")
    assert table.loc["t1", "first_move_pct"] == 100.0 and table.loc["t1", "lowest_pct"] == 50.0
    assert table.loc["all", "episodes"] == 4 and table.loc["all", "first_move_pct"] == 75.0
    assert table.loc["all", "first_move_low"] < 75.0 < table.loc["all", "first_move_high"]
    assert table.loc["all", "lowest_pair_pct"] == 75.0
    assert "| a | all | 1 | 4 | 75% [" in grounding_markdown(grounding_table(rows))


def test_a_lowest_point_at_the_named_destination_is_on_the_named_pair_not_the_named_object(
        tmp_path):
    """Told to put the spoon on the towel, a policy that goes down at the towel read the
    instruction's pair but not its object; one that goes down at the carrot read neither."""
    from tap_core.data.trace import save_trace
    from tap_core.evaluation.grounding import grounding_rows

    objects = {"spoon": (0.30, -0.10), "towel": (0.40, -0.12), "carrot": (0.30, 0.10)}
    roles = {"spoon": "target", "towel": "other", "carrot": "other"}
    episodes = []
    for i, goal in enumerate(("towel", "carrot", "spoon")):
        path = np.asarray(_towards(objects[goal]))
        n = len(path)
        save_trace(Trace(t=np.arange(n) * 0.2, ee_pos=path, gripper_opening=np.zeros(n),
                         gripper_cmd=np.zeros(n - 1),
                         object_pos={k: np.tile([x, y, 0.02], (n, 1))
                                     for k, (x, y) in objects.items()},
                         finger_contacts={k: np.zeros((n, 2), bool) for k in objects},
                         roles=roles), tmp_path / f"t{i}.npz")
        episodes.append({"model": "m", "task": "shared_put_spoon_on_towel",
                         "scenario": "standard", "seed": i, "trial": i, "success": False,
                         "trace": f"t{i}.npz"})
    rows = grounding_rows(pd.DataFrame(episodes), [tmp_path])
    assert rows["lowest"].tolist() == ["towel", "carrot", "spoon"]
    assert rows["destination"].tolist() == ["towel"] * 3
    assert rows["lowest_named"].tolist() == [False, False, True]
    assert rows["lowest_on_pair"].tolist() == [True, False, True]


def _seeded_rows(hits: dict[str, list[bool]]) -> pd.DataFrame:
    """Shared-table rows of models named `<arm>@seed<N>`, episode i the same for every model."""
    return pd.DataFrame([
        {"model": model, "task": "shared_put_spoon_on_towel", "scenario": "standard",
         "seed": 30000 + i, "trial": i, "success": False, "first_move_named": hit,
         "lowest_named": hit, "lowest_on_pair": hit} for model, column in hits.items()
        for i, hit in enumerate(column)])


def test_an_arm_over_training_seeds_is_one_row_with_each_seeds_share():
    rows = _seeded_rows({"tap_stage2@seed0": [True] * 8 + [False] * 2,
                         "tap_stage2@seed1": [True] * 4 + [False] * 6})
    row = grounding_table(rows).set_index("task").loc["all"]
    assert row["model"] == "tap_stage2" and row["seeds"] == 2 and row["episodes"] == 20
    assert row["lowest_pct"] == 60.0  # the mean of the seeds' 80 and 40
    assert json.loads(row["lowest_per_seed"]) == {"0": 80.0, "1": 40.0}
    assert row["lowest_low"] < 60.0 < row["lowest_high"]
    text = grounding_markdown(grounding_table(rows))
    assert "| tap_stage2 | all | 2 | 20 | 60% [" in text and "(s0 80, s1 40)" in text


def test_arms_are_paired_on_the_same_shared_table_episodes_per_seed_and_pooled():
    rows = _seeded_rows({"tap_stage2@seed0": [True] * 6 + [False] * 4,
                         "standard_bc@seed0": [True] * 2 + [False] * 8,
                         "tap_stage2@seed1": [False] * 10,
                         "standard_bc@seed1": [True] + [False] * 9})
    paired = grounding_paired(rows)
    assert set(paired["episodes"]) == {"shared table, first move", "shared table, lowest point"}
    low = paired[paired["episodes"] == "shared table, lowest point"].set_index("train_seed")
    assert (low.loc[0, "a_only"], low.loc[0, "b_only"], low.loc[0, "pairs"]) == (4, 0, 10)
    assert (low.loc[1, "a_only"], low.loc[1, "b_only"]) == (0, 1)
    assert (low.loc["pooled", "a_only"], low.loc["pooled", "b_only"]) == (4, 1)
    assert set(low["a"]) == {"tap_stage2"} and set(low["b"]) == {"standard_bc"}


@pytest.mark.parametrize("task", sorted(SHARED_SCENE))
def test_the_shared_table_holds_every_objects_of_its_tasks_and_the_instruction_names_the_target(
        task):
    env = make_env(task, None, 30000, image_size=64, render_seg=False)
    env.reset(seed=30000)
    wanted = {o for t in SHARED_SCENE_TASKS for o in (TASKS[t].source, TASKS[t].destination)}
    assert set(env.roles) == wanted
    base = TASKS[task.removeprefix("shared_")]
    assert env.roles[base.source] == "target" and env.instruction in base.instructions
    assert task not in TASKS  # play and the other-task data never draw it


def test_tap_report_shows_the_grounding_table_of_a_store_of_shared_table_episodes(tmp_path,
                                                                                   capsys):
    """A store of only shared-table episodes: no real-world or SIMPLER section, the grounding
    table read from the stored traces (the expert goes down at what it is told)."""
    from tap_core.cli import main

    url = f"sqlite:///{tmp_path / 'results.db'}"
    assert main(["evaluate", "--checkpoint", "expert", "--tasks", *sorted(SHARED_SCENE),
                 "--trials", "1", "--split", "test", "--store", url, "--workers", "1"]) == 0
    capsys.readouterr()
    assert main(["report", "--store", url]) == 0
    out = capsys.readouterr().out
    assert "### Grounding" in out and "### Real-world protocol" not in out
    assert "| expert | all | 1 | 2 | " in out and "| 100% [" in out
    assert main(["report", "--store", url, "--markdown"]) == 0  # empty tables, no crash
