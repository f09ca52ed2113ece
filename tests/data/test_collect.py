"""`tap collect play` and `tap collect expert` end to end, tiny budgets, into tmp_path."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from tap_core.cli import main
from tap_core.data import collect, play
from tap_core.data.episode import list_episodes, read_episode, read_meta
from tap_core.errors import ConfigError
from tap_core.sim import SHARED_SCENE

os.environ.setdefault("MUJOCO_GL", "egl")


def test_play_plan_splits_hours_into_sessions_of_n_episodes() -> None:
    cfg = play.PlayConfig(reset_every=4)
    jobs = collect.plan_play(0.05, 0, cfg, ["a", "b"])  # 180 s = 15 episodes of 12 s
    assert [j.num_episodes for j in jobs] == [4, 4, 4, 3]
    assert [j.first_episode for j in jobs] == [0, 4, 8, 12]
    assert [j.task for j in jobs] == ["a", "b", "a", "b"]  # scenes rotate per session
    assert jobs[0].reset_kind == "shuffle"
    assert collect.plan_play(0.05, 0, cfg, ["a", "b"]) == jobs  # deterministic
    with pytest.raises(ConfigError, match="hours"):
        collect.plan_play(-1.0, 0, cfg, ["a"])


def test_collect_play_writes_5hz_episodes_and_resumes(tmp_path, capsys) -> None:
    out = tmp_path / "play"
    argv = ["collect", "play", "--hours", "0.003", "--out", str(out), "--workers", "1"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "contact in" in printed and "objects moved per episode" in printed
    eps = list_episodes(out)
    assert [p.name for p in eps] == ["play-s0-000000"]  # 10.8 s of play: one 12 s episode
    ep = read_episode(eps[0])
    cfg = play.PlayConfig()
    assert ep.source == "play" and ep.instruction == "" and ep.control_hz == 5.0
    assert ep.num_steps == cfg.steps_per_episode // 5 == 60
    assert ep.frames.shape == (61, 128, 128, 3) and ep.seg.shape == (61, 128, 128)
    assert ep.meta["source_control_hz"] == 25.0 and ep.meta["downsample_factor"] == 5
    assert 0.0 <= ep.meta["contact_share"] <= 1.0
    # the count is the number of named objects that moved, each an object of the scene
    assert ep.meta["objects_moved"] == len(ep.meta["moved_objects"])
    assert set(ep.meta["moved_objects"]) <= set(ep.meta["object_pos_end"])
    assert ep.meta["play_config"]["v_size"] == cfg.v_size
    # the 5 Hz actions move the EE the way the recorded states say (open-loop deltas)
    moved = ep.states[-1, :3] - ep.states[0, :3]  # closed loop on the commanded pose
    assert np.linalg.norm(ep.actions[:, :3].sum(0) - moved) < 0.03
    assert np.all(ep.actions[:, 6] >= 0) and np.all(ep.actions[:, 6] <= 1)
    mtime = (eps[0] / "meta.json").stat().st_mtime_ns
    assert main(argv) == 0  # resumed: nothing new
    assert "0 episodes written, 1 already on disk" in capsys.readouterr().out
    assert [p.name for p in list_episodes(out)] == ["play-s0-000000"]
    assert (eps[0] / "meta.json").stat().st_mtime_ns == mtime


def test_play_resume_inside_a_session_reproduces_the_same_episode(tmp_path) -> None:
    cfg = play.PlayConfig(reset_every=2, episode_seconds=2.0)
    whole = collect.collect_play(4 / 3600, tmp_path / "a", 1, seed=3, cfg=cfg)
    assert whole["episodes_written"] == 2
    # a run interrupted after the first episode of the session
    part = tmp_path / "b"
    collect.collect_play(4 / 3600, part, 1, seed=3, cfg=cfg)
    second = sorted((part / "episodes").iterdir())[1]
    for f in second.iterdir():
        f.unlink()
    second.rmdir()
    resumed = collect.collect_play(4 / 3600, part, 1, seed=3, cfg=cfg)
    assert resumed["episodes_written"] == 1 and resumed["episodes_skipped_existing"] == 1
    a = read_episode(tmp_path / "a" / "episodes" / second.name)
    b = read_episode(second)
    assert np.array_equal(a.frames, b.frames) and np.array_equal(a.actions, b.actions)


def test_collect_play_two_workers(tmp_path) -> None:
    cfg = play.PlayConfig(reset_every=1, episode_seconds=2.0)
    summary = collect.collect_play(4 / 3600, tmp_path, 2, seed=1, cfg=cfg)
    assert summary["episodes_written"] == 2
    metas = [read_meta(p) for p in list_episodes(tmp_path)]
    assert [m["meta"]["session"] for m in metas] == [0, 1]
    assert metas[0]["meta"]["scene"] != metas[1]["meta"]["scene"]
    # the data do not depend on the number of workers
    collect.collect_play(4 / 3600, tmp_path / "one", 1, seed=1, cfg=cfg)
    for a, b in zip(list_episodes(tmp_path), list_episodes(tmp_path / "one"), strict=True):
        assert a.name == b.name
        assert np.array_equal(read_episode(a).frames, read_episode(b).frames)


def test_collect_expert_keeps_successes_and_resumes(tmp_path, capsys) -> None:
    out = tmp_path / "expert"
    argv = ["collect", "expert", "--task", "put_carrot_on_plate", "--episodes", "2",
            "--out", str(out), "--seed", "0"]
    assert main(argv) == 0
    assert "attempts failed" in capsys.readouterr().out
    eps = list_episodes(out)
    assert len(eps) == 2
    for path in eps:
        ep = read_episode(path)
        assert ep.source == "expert" and ep.task == "put_carrot_on_plate"
        assert ep.instruction and ep.control_hz == 5.0
        assert ep.meta["success"] is True
        assert ep.frames.shape[0] == ep.num_steps + 1
    assert main(argv) == 0
    assert "0 episodes written, 2 already on disk" in capsys.readouterr().out
    assert len(list_episodes(out)) == 2
    ledger = json.loads((out / collect.FAILED_LEDGER).read_text())
    # seed 0: the first two attempts succeed, so no attempt is recorded as failed and the
    # stored episodes are attempts 0 and 1
    assert ledger == {}
    assert sorted(int(p.name.rsplit("-", 1)[1]) for p in eps) == [0, 1]


def test_collect_other_task_demos_have_no_instruction(tmp_path) -> None:
    out = tmp_path / "other"
    argv = ["collect", "expert", "--task", "lift_block", "--episodes", "1", "--out", str(out),
            "--source", "other_task"]
    assert main(argv) == 0
    ep = read_episode(list_episodes(out)[0])
    assert ep.source == "other_task" and ep.instruction == ""
    assert ep.meta["task_instruction"]  # kept in meta, not where the loader reads it


def test_collect_expert_records_demos_on_the_shared_table(tmp_path) -> None:
    """tap experiment --grounding's demos: a shared-table task is collected like any other,
    with every object of the shared table in its scene."""
    argv = ["collect", "expert", "--task", "shared_put_spoon_on_towel", "--episodes", "1",
            "--out", str(tmp_path)]
    assert main(argv) == 0
    ep = read_episode(list_episodes(tmp_path)[0])
    assert ep.task == "shared_put_spoon_on_towel" and ep.meta["success"] is True
    assert "spoon" in ep.instruction and "towel" in ep.instruction
    assert set(SHARED_SCENE["shared_put_spoon_on_towel"].others) == {"carrot", "plate"}


def test_collect_expert_rejects_unknown_task(tmp_path, capsys) -> None:
    argv = ["collect", "expert", "--task", "fold_laundry", "--episodes", "1",
            "--out", str(tmp_path)]
    assert main(argv) == 2
    assert "fold_laundry" in capsys.readouterr().err


def test_collect_expert_counts_failures_and_does_not_retry_them(tmp_path, capsys) -> None:
    out = tmp_path / "noisy"
    argv = ["collect", "expert", "--task", "put_carrot_on_plate", "--episodes", "3",
            "--out", str(out), "--noise", "3", "--max-attempts", "4"]
    main(argv)  # heavy jitter: some attempts fail
    first = capsys.readouterr()
    ledger = json.loads((out / collect.FAILED_LEDGER).read_text())
    failed = ledger["put_carrot_on_plate-standard-s0-n3"]
    stored = list_episodes(out)
    assert failed and len(failed) + len(stored) == 4
    assert f"{len(failed)} of 4 attempts failed" in first.out
    assert all(read_meta(p)["meta"]["success"] for p in stored)  # failures are not stored
    assert all("-n3-" in p.name for p in stored)
    if len(stored) < 3:
        assert "only" in first.err  # short of the target: said, not hidden
    main(argv)
    again = capsys.readouterr().out
    assert "0 of 0 attempts failed" in again and f"{len(failed)} failed in earlier runs" in again


def test_play_refuses_to_mix_settings_in_one_folder(tmp_path) -> None:
    cfg = play.PlayConfig(reset_every=1, episode_seconds=0.4)
    collect.collect_play(0.4 / 3600, tmp_path, 1, cfg=cfg)
    with pytest.raises(ConfigError, match="reset_every"):
        collect.collect_play(0.4 / 3600, tmp_path, 1, cfg=play.PlayConfig(reset_every=2,
                                                                          episode_seconds=0.4))
    assert len(list_episodes(tmp_path)) == 1  # nothing stored is touched


def test_spread_over_hands_the_sessions_and_the_attempts_to_what_it_names(tmp_path) -> None:
    """A cluster's seam: within spread_over, play sessions and expert attempts go to the given
    callables (here, recorders around the local ones), and the episodes come out the same."""
    seen = {"sessions": 0, "attempts": 0}

    def sessions(fn, jobs, *args, **kwargs):
        jobs = list(jobs)
        seen["sessions"] += len(jobs)
        return collect.run_pool(fn, jobs, *args, **kwargs)

    def attempts(jobs, workers):
        seen["attempts"] += len(jobs)
        return collect.run_attempts(jobs, workers)

    cfg = play.PlayConfig(reset_every=2, episode_seconds=2.0)
    with collect.spread_over(sessions, attempts):
        collect.collect_play(4 / 3600, tmp_path / "play", 1, seed=3, cfg=cfg)
        assert main(["collect", "expert", "--task", "put_carrot_on_plate", "--episodes", "1",
                     "--out", str(tmp_path / "expert"), "--seed", "0"]) == 0
    assert seen["sessions"] == 1 and seen["attempts"] >= 1
    assert len(list_episodes(tmp_path / "play")) == 2
    assert len(list_episodes(tmp_path / "expert")) == 1
    # outside the block, collection is this machine's again
    before = dict(seen)
    collect.collect_play(4 / 3600, tmp_path / "play2", 1, seed=3, cfg=cfg)
    assert seen == before
