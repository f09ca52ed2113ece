"""Task-irrelevant demos: failed attempts are kept, no instruction is stored, and the scenes
may be drawn from the train visual pool (target-task demos stay in the standard scene)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from tap_core.cli import main
from tap_core.data import collect
from tap_core.data.episode import list_episodes, read_episode, read_meta
from tap_core.errors import ConfigError
from tap_core.sim import OTHER_TASKS
from tap_core.sim import visuals as vis

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True)
def _free_envs():
    yield
    collect._shutdown_pools()


def test_other_task_demos_keep_failed_attempts_without_instruction(tmp_path) -> None:
    # heavy jitter: some of the first 4 attempts fail (see test_collect's noise-3 test)
    s = collect.collect_expert("put_carrot_on_plate", 4, tmp_path, 1, noise=3.0,
                               source="other_task")
    stored = [read_meta(p) for p in list_episodes(tmp_path)]
    assert s["kept"] == len(stored) == 4 and s["failed"] >= 1
    assert sorted(m["meta"]["attempt"] for m in stored) == [0, 1, 2, 3]  # none dropped
    assert any(m["meta"]["success"] is False for m in stored)
    assert all(m["instruction"] == "" and m["source"] == "other_task" for m in stored)


def test_target_task_demos_still_drop_failures(tmp_path) -> None:
    s = collect.collect_expert("put_carrot_on_plate", 2, tmp_path, 1, noise=3.0,
                               max_attempts=4)
    assert all(read_meta(p)["meta"]["success"] for p in list_episodes(tmp_path))
    assert s["written"] == len(list_episodes(tmp_path)) <= 2
    assert "visuals" not in read_meta(list_episodes(tmp_path)[0])["meta"]  # standard scene


def test_cli_keeps_failures_for_other_task(tmp_path, capsys) -> None:
    argv = ["collect", "expert", "--task", "put_carrot_on_plate", "--episodes", "4", "--out",
            str(tmp_path), "--noise", "3", "--source", "other_task"]
    assert main(argv) == 0
    assert "(kept)" in capsys.readouterr().out
    assert len(list_episodes(tmp_path)) == 4


def test_other_task_demos_under_the_train_pool(tmp_path) -> None:
    task = OTHER_TASKS[-1]
    collect.collect_expert(task, 2, tmp_path / "train", 1, source="other_task",
                           visuals="train")
    collect.collect_expert(task, 1, tmp_path / "std", 1, source="other_task")
    paths = list_episodes(tmp_path / "train")
    assert [p.name for p in paths] == [f"{task}-train-s0-0000{i}" for i in range(2)]
    drawn = [read_meta(p)["meta"]["visuals"] for p in paths]
    assert all(d["pool"] == "train" and d["tablecloth"] in vis.TRAIN_TEXTURES for d in drawn)
    assert drawn[0] != drawn[1]  # one draw per attempt
    assert drawn[0] == collect.attempt_visuals("train", 0, 0).meta()
    a = read_episode(paths[0]).frames[0].astype(int)
    b = read_episode(list_episodes(tmp_path / "std")[0]).frames[0].astype(int)
    assert np.abs(a - b).mean() > 5
    with pytest.raises(ConfigError, match="scenario 'standard'"):
        collect.collect_expert(task, 1, tmp_path / "x", 1, scenario="viewpoint", visuals="train")
    with pytest.raises(ConfigError, match="visuals='sunset'"):
        collect.collect_expert(task, 1, tmp_path / "x", 1, visuals="sunset")
