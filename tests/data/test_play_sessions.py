"""Play across scenes: short sessions spread over workers and scenes, resets put distractor
objects on the table, and each session is rendered under a draw of the train visual pool."""

from __future__ import annotations

import os

import numpy as np

from tap_core.data import collect, play
from tap_core.data.episode import list_episodes, read_episode, read_meta
from tap_core.sim import TASKS
from tap_core.sim import visuals as vis
from tap_core.sim.env import CAT
from tap_core.sim.layout import TABLE_REGION
from tap_core.sim.objects import DISTRACTOR_OBJECTS
from tap_core.sim.perturb import DISTRACTOR_REGION

os.environ.setdefault("MUJOCO_GL", "egl")


def test_half_an_hour_of_play_spreads_over_scenes_and_workers() -> None:
    cfg = play.PlayConfig()
    jobs = collect.plan_play(0.5, 0, cfg, play.play_scenes(cfg))
    assert len(jobs) == 6 and all(j.num_episodes == 25 for j in jobs)  # not 1 session of 150
    assert len({j.task for j in jobs}) == 6  # a new scene per session
    assert {j.reset_kind for j in jobs} >= {"shuffle", "add"}
    assert max(j.extra_objects for j in jobs) >= 1
    # 5 robot-hours (the default scale) visit every scene of the sim several times
    long = collect.plan_play(5.0, 0, cfg, play.play_scenes(cfg))
    assert {j.task for j in long} == set(TASKS)
    assert min(sum(j.task == t for j in long) for t in TASKS) >= 3


def _session(tmp_path, extra: int, visuals: str = "train", session: int = 0) -> list[dict]:
    cfg = play.PlayConfig(episode_seconds=1.0, visuals=visuals)
    job = collect.PlayJob(session, "put_carrot_on_plate", extra, "add", 0, 1)
    play.run_session(job, cfg, 0, str(tmp_path), play.NullProgress())
    return [read_meta(p) for p in list_episodes(tmp_path)]


def test_reset_distractors_are_on_the_table_and_in_view(tmp_path) -> None:
    meta = _session(tmp_path, extra=2)[0]["meta"]
    assert meta["extra_objects"] == 2 and len(meta["distractors"]) == 2
    assert set(meta["distractors"]) <= set(DISTRACTOR_OBJECTS)
    x0, x1, y0, y1 = DISTRACTOR_REGION
    for name in meta["distractors"]:
        x, y, z = meta["object_pos_end"][name]
        assert x0 - 0.05 <= x <= x1 + 0.05 and y0 - 0.05 <= y <= y1 + 0.05
        assert 0.0 < z < 0.06  # resting on the table, not parked below it
    ep = read_episode(list_episodes(tmp_path)[0])
    assert (ep.seg[0] == CAT["distractor"]).sum() > 20  # the camera sees them
    # the task objects are still on the table too
    tx0, tx1 = TABLE_REGION[:2]
    assert all(tx0 - 0.1 < p[0] < tx1 + 0.1 for p in meta["object_pos_end"].values())


def test_sessions_draw_their_visuals_from_the_train_pool(tmp_path) -> None:
    metas = [_session(tmp_path / str(s), extra=0, session=s)[0]["meta"] for s in range(3)]
    drawn = [m["visuals"] for m in metas]
    assert all(d["pool"] == "train" and d["tablecloth"] in vis.TRAIN_TEXTURES for d in drawn)
    for d in drawn:
        assert vis.in_train_camera(d["camera_azimuth"], d["camera_elevation"],
                                   d["camera_distance"], d["camera_roll"])
        assert vis.TRAIN_LIGHTING.contains(d["light_intensity"], d["light_direction"],
                                           d["light_color"])
    assert len({d["camera_azimuth"] for d in drawn}) == 3  # a new draw per session
    assert drawn[0] == play.session_visuals(play.PlayConfig(), 0, 0).meta()  # from the seed
    standard = _session(tmp_path / "std", extra=0, visuals="standard")[0]["meta"]["visuals"]
    assert standard == vis.Visuals().meta()
    a = read_episode(list_episodes(tmp_path / "0")[0]).frames[0].astype(int)
    b = read_episode(list_episodes(tmp_path / "std")[0]).frames[0].astype(int)
    assert np.abs(a - b).mean() > 5  # the tablecloth and camera really changed the frames
