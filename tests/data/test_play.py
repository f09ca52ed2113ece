"""Algorithm 1 (random play), one test per step, plus the executor in the sim."""

from __future__ import annotations

import numpy as np
import pytest

from tap_core.data import play
from tap_core.data.play import PlayConfig
from tap_core.errors import ConfigError

CFG = PlayConfig(teleop_poses=4000)


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def test_config_defaults_follow_the_paper() -> None:
    cfg = PlayConfig()
    assert cfg.v_size == pytest.approx(0.05)
    assert cfg.bounds_low == (0.10, -0.20, 0.008) and cfg.bounds_high == (0.45, 0.25, 0.30)
    assert cfg.control_hz == 25.0 and cfg.downsample_factor == 5
    # N episodes of episode_seconds: a reset every 5 robot-minutes (the paper's came every 30),
    # so half an hour of play is 6 sessions, spread over workers and scenes
    assert cfg.reset_every * cfg.episode_seconds == pytest.approx(5 * 60)
    assert cfg.visuals == "train"
    assert cfg.steps_per_episode % cfg.downsample_factor == 0


@pytest.mark.parametrize(
    "bad",
    [
        {"v_size": 0.0},
        {"sigma": float("nan")},
        {"c_max": 0},
        {"p_object": 1.5},
        {"bounds_low": (0.5, 0.0, 0.0), "bounds_high": (0.4, 0.1, 0.1)},
        {"z_contact": 0.1, "z_thresh": 0.05},
        {"d_min": 5.0},
        {"visuals": "sunset"},
    ],
)
def test_config_rejects_bad_values(bad: dict) -> None:
    with pytest.raises(ConfigError):
        PlayConfig(**bad)


def test_teleop_coverage_spans_and_overshoots_the_workspace() -> None:
    raw = play.simulate_teleop_coverage(CFG, rng())
    assert raw.shape == (CFG.teleop_poses, 4)
    outside = ~np.all((raw[:, :3] >= CFG.low) & (raw[:, :3] <= CFG.high), axis=1)
    assert 0 < outside.mean() < 0.5  # some overshoot for step 1 to remove, mostly inside
    span = raw[:, :3].max(0) - raw[:, :3].min(0)
    assert np.all(span > 0.8 * (CFG.high - CFG.low))  # sweeps cover every axis of B
    assert np.all(np.abs(raw[:, 3]) <= CFG.yaw_range)
    assert np.array_equal(raw, play.simulate_teleop_coverage(CFG, rng()))


def test_filter_to_bounds_keeps_exactly_the_inside_poses() -> None:
    lo, hi = np.zeros(3), np.ones(3)
    poses = np.array([[0.5, 0.5, 0.5, 0], [1.0, 1.0, 0.0, 0], [1.01, 0.5, 0.5, 0],
                      [0.5, -0.01, 0.5, 0]])
    kept = play.filter_to_bounds(poses, lo, hi)
    assert np.array_equal(kept, poses[:2])


def test_voxel_downsample_keeps_at_most_one_pose_per_voxel() -> None:
    poses = rng(1).uniform(0, 0.3, (3000, 4))
    lib = play.voxel_downsample(poses, 0.05, np.zeros(3))
    voxels = np.floor(lib[:, :3] / 0.05).astype(int)
    assert len({tuple(v) for v in voxels}) == len(lib)  # unique voxels
    assert len(lib) == 6**3  # 3000 uniform poses fill all 216 voxels
    # the kept pose is the one nearest its voxel centre
    centre = (voxels[0] + 0.5) * 0.05
    same = np.all(np.floor(poses[:, :3] / 0.05).astype(int) == voxels[0], axis=1)
    best = np.min(np.linalg.norm(poses[same, :3] - centre, axis=1))
    assert np.linalg.norm(lib[0, :3] - centre) == pytest.approx(best)
    # independent of the order of P_raw
    shuffled = poses[rng(2).permutation(len(poses))]
    assert np.array_equal(play.voxel_downsample(shuffled, 0.05, np.zeros(3)), lib)


def test_pose_library_lies_inside_bounds() -> None:
    lib = play.build_pose_library(CFG, rng())
    assert len(lib) > 100
    assert np.all(lib[:, :3] >= CFG.low) and np.all(lib[:, :3] <= CFG.high)


def test_sample_waypoints_respects_d_min() -> None:
    lib = play.build_pose_library(CFG, rng())
    start = np.array([0.3, -0.09, 0.26, 0.0])
    wps = play.sample_waypoints(lib, 200, 0.08, rng(3), start=start)
    chain = np.vstack([start, wps])
    steps = np.linalg.norm(np.diff(chain[:, :3], axis=0), axis=1)
    assert steps.min() >= 0.08
    assert all(any(np.array_equal(w, p) for p in lib) for w in wps[:20])  # drawn from the library
    with pytest.raises(ConfigError, match="d_min"):
        play.sample_waypoints(lib[:1], 2, 0.08, rng(), start=lib[0])


def _longest_high_run(z: np.ndarray, z_thresh: float) -> int:
    best = run = 0
    for value in z:
        run = run + 1 if value > z_thresh else 0
        best = max(best, run)
    return best


@pytest.mark.parametrize("c_max", [1, 2, 4])
def test_contact_heuristic_bounds_runs_above_z_thresh(c_max: int) -> None:
    wps = rng(c_max).uniform([0.1, -0.2, -0.01, 0], [0.45, 0.25, 0.30, 0], (500, 4))
    wps[100:150, 2] = 0.25  # a long high stretch
    assert _longest_high_run(wps[:, 2], 0.06) > c_max
    out, pushed = play.contact_heuristic(wps, 0.06, c_max, 0.015)
    assert _longest_high_run(out[:, 2], 0.06) <= c_max
    assert np.all(out[pushed, 2] == 0.015) and pushed.any()
    assert np.array_equal(out[~pushed], wps[~pushed])  # nothing else changes
    assert np.array_equal(out[:, [0, 1, 3]], wps[:, [0, 1, 3]])


def test_aim_at_objects_moves_only_low_waypoints_inside_b() -> None:
    wps = np.tile([0.3, 0.0, 0.05, 0.0], (50, 1))
    low_mask = np.zeros(50, bool)
    low_mask[::2] = True
    objects = np.array([[0.2, 0.1, 0.3], [0.44, 0.24, 3.0]])
    out, aimed = play.aim_at_objects(wps, low_mask, objects, 1.0, 0.02, 0.01, CFG.low, CFG.high,
                                     rng())
    assert np.array_equal(aimed, low_mask)  # p_object = 1: every low waypoint
    assert np.array_equal(out[~aimed], wps[~aimed])
    assert np.all(out[aimed, 2] == 0.01)  # down to object level
    dist = np.linalg.norm(out[aimed, None, :2] - objects[None, :, :2], axis=2)
    nearest = np.argmin(dist, axis=1)
    assert np.all(dist.min(axis=1) < 0.1)
    # fingers close across the object's long axis: yaw = object yaw modulo pi (+- noise)
    yaw_err = play.wrap_angle(2 * (out[aimed, 3] - objects[nearest, 2])) / 2
    assert np.all(np.abs(yaw_err) < 0.7)
    assert np.all(out[:, :2] >= CFG.low[:2]) and np.all(out[:, :2] <= CFG.high[:2])
    same, none = play.aim_at_objects(wps, low_mask, objects, 0.0, 0.02, 0.01, CFG.low, CFG.high,
                                     rng())
    assert np.array_equal(same, wps) and not none.any()  # p_object = 0 is the paper's rule


def test_insert_approach_hovers_above_aimed_waypoints_with_open_gripper() -> None:
    wps = np.array([[0.2, 0.0, 0.2, 0.0, 1.0], [0.3, 0.1, 0.015, 0.5, 0.0],
                    [0.4, 0.0, 0.1, 0.0, 0.0]])
    out = play.insert_approach(wps, np.array([False, True, False]), 0.07, 1.0)
    assert out.shape == (4, 5)
    assert np.array_equal(out[[0, 2, 3]], wps)
    assert np.array_equal(out[1], [0.3, 0.1, 0.07, 0.5, 1.0])


def test_gripper_closes_only_at_low_waypoints_or_carries() -> None:
    wps = rng().uniform([0.1, -0.2, -0.01, 0], [0.45, 0.25, 0.30, 0], (400, 4))
    out = play.assign_gripper(wps, 0.06, 0.6, 1.0, 0.0, rng())
    g = out[:, 4]
    assert set(np.unique(g)) == {0.0, 1.0}
    for i in np.flatnonzero(g == 0.0):  # closed: at a low waypoint or carried from one
        assert wps[i, 2] <= 0.06 or (i > 0 and g[i - 1] == 0.0)


def test_cosine_interpolation_is_smooth_and_hits_waypoints() -> None:
    wps = np.array([[0.2, 0.0, 0.2, 0.0, 1.0], [0.3, 0.1, 0.05, 3.0, -1.0],
                    [0.3, 0.1, 0.2, -3.0, -1.0]])
    out = play.cosine_interpolate(wps, [20, 10], dwell=5)
    assert out.shape == (35, 5)
    assert np.allclose(out[19, :4], wps[1, :4]) and np.allclose(out[-1, :4], wps[2, :4])
    assert np.allclose(out[19:25, :4], wps[1, :4])  # held while the gripper closes
    assert np.all(out[:19, 4] == 1.0) and np.all(out[19:, 4] == -1.0)
    v = np.linalg.norm(np.diff(out[:20, :3], axis=0), axis=1)
    assert v[0] < v[9] and v[-1] < v[9]  # slow-fast-slow
    # yaw goes the short way round through pi (3.0 -> -3.0 is 0.28 rad, not 6 rad)
    assert np.max(np.abs(play.wrap_angle(np.diff(out[24:, 3])))) < 0.1
    with pytest.raises(ConfigError):
        play.cosine_interpolate(wps, [10])


def test_segment_steps_keep_peak_speed_under_the_limit() -> None:
    p0, p1 = np.array([0.1, 0, 0.1, 0, 1]), np.array([0.4, 0.2, 0.1, 0, 1])
    n = play.segment_steps(p0, p1, CFG)
    out = play.cosine_interpolate(np.vstack([p0, p1]), [n])
    speed = np.linalg.norm(np.diff(out[:, :3], axis=0), axis=1) * CFG.control_hz
    assert speed.max() <= CFG.max_speed * 1.001


def test_noise_never_leaves_b() -> None:
    lo, hi = CFG.low, CFG.high
    pts = rng().uniform(lo, hi, (5000, 3))
    pts[:1000] = lo  # on the walls and corners
    pts[1000:2000] = hi
    noisy = play.add_boundary_aware_noise(pts, 0.05, lo, hi, rng(1))
    assert np.all(noisy >= lo) and np.all(noisy <= hi)
    mid = (lo + hi) / 2
    centre = play.add_boundary_aware_noise(np.tile(mid, (5000, 1)), 0.002, lo, hi, rng(2))
    assert np.std(centre - mid) == pytest.approx(0.002, rel=0.05)  # full sigma in the middle
    near = np.tile(lo + 0.003, (5000, 1))
    std_near = np.std(play.add_boundary_aware_noise(near, 0.002, lo, hi, rng(3)) - near)
    assert std_near < 0.0012  # shrunk next to a wall


def test_plan_targets_stays_in_b_and_makes_low_visits() -> None:
    lib = play.build_pose_library(CFG, rng())
    start = np.array([0.3, -0.09, 0.26, 0.0, 1.0])
    objects = np.array([[0.3, 0.0, 0.0], [0.25, 0.1, 1.0]])
    targets, stats = play.plan_targets(start, 1500, lib, CFG, rng(5), objects=objects)
    assert targets.shape == (1500, 5)
    assert np.all(targets[:, :3] >= CFG.low) and np.all(targets[:, :3] <= CFG.high)
    assert (targets[:, 2] < CFG.z_thresh).mean() > 0.1
    assert stats["pushed_down"] > 0 and stats["aimed_at_object"] > 0
    step = np.linalg.norm(np.diff(targets[:, :3], axis=0), axis=1)
    assert step.max() < CFG.max_speed / CFG.control_hz + 6 * CFG.sigma
    again, _ = play.plan_targets(start, 1500, lib, CFG, rng(5), objects=objects)
    assert np.array_equal(targets, again)


def test_object_resets_shuffle_add_remove_within_limits() -> None:
    plan = play.plan_object_resets(300, rng(), n_min=0, n_max=3)
    assert plan[0] == ("shuffle", 0)
    kinds = {k for k, _ in plan}
    assert kinds == {"shuffle", "add", "remove"}
    extras = [e for _, e in plan]
    assert min(extras) == 0 and max(extras) == 3
    for (_, before), (kind, after) in zip(plan, plan[1:], strict=False):
        assert after - before == {"shuffle": 0, "add": 1, "remove": -1}[kind]


TOP_DOWN = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def test_commanded_action_moves_the_commanded_pose_onto_the_target() -> None:
    from scipy.spatial.transform import Rotation

    cmd_pos, cmd_rot = np.array([0.22, 0.0, 0.15]), play.yaw_rotation(3.0, TOP_DOWN)
    target = np.array([0.25, 0.01, 0.12, -3.0, 0.0])
    a = play.commanded_action(target, cmd_pos, cmd_rot, TOP_DOWN)
    assert a.shape == (7,) and a.dtype == np.float32
    assert np.allclose(cmd_pos + a[:3], target[:3], atol=1e-6)
    # world-frame rotation delta: R(a) @ commanded = top-down at the target yaw
    reached = Rotation.from_rotvec(a[3:6]).as_matrix() @ cmd_rot
    assert np.allclose(reached, play.yaw_rotation(-3.0, TOP_DOWN), atol=1e-5)
    assert np.linalg.norm(a[3:6]) == pytest.approx(2 * np.pi - 6.0, abs=1e-5)  # short way
    assert a[6] == 0.0


def test_filter_reachable_keeps_reachable_poses() -> None:
    lib = play.build_pose_library(CFG, rng())
    kept = play.filter_reachable(lib, lambda p: p[0] < 0.3)
    assert len(kept) > 0 and np.all(kept[:, 0] < 0.3)
    assert len(kept) == int(np.sum(lib[:, 0] < 0.3))
    with pytest.raises(ConfigError, match="reachable"):
        play.filter_reachable(lib, lambda p: False)


def test_contact_share_counts_5hz_steps_with_any_contact() -> None:
    flags = np.zeros(23, bool)
    flags[[1, 12, 13]] = True  # groups 0 and 2 of 4 whole groups; the tail is dropped
    flags[21] = True
    assert play.contact_share(flags, 5) == pytest.approx(2 / 4)
    assert play.contact_flags({"finger_contacts": {"a": (False, False), "b": (False, True)}})
    assert not play.contact_flags({"finger_contacts": {"a": (False, False)}})


def test_objects_moved_uses_the_threshold() -> None:
    start = {"carrot": np.zeros(3), "plate": np.zeros(3), "spoon": np.zeros(3)}
    end = {"carrot": np.array([0.05, 0, 0]), "plate": np.array([0.01, 0, 0]),
           "spoon": np.array([0, 0, 0.021])}
    assert play.objects_moved(start, end, 0.02) == ["carrot", "spoon"]


def test_play_episode_tracks_targets_in_the_sim() -> None:
    pytest.importorskip("mujoco")
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from tap_core.sim import make_env

    cfg = PlayConfig(teleop_poses=4000, episode_seconds=3.0)
    env = make_env("put_carrot_on_plate", seed=0, control_hz=cfg.control_hz)
    obs = env.reset()
    pose = np.array([*env.controller.target_pos, env.ee_yaw(), cfg.gripper_open])
    lib = play.filter_reachable(play.build_pose_library(cfg, rng()), play.ik_reachable(env))
    assert len(lib) > 100
    targets, _ = play.plan_targets(pose, cfg.steps_per_episode, lib, cfg, rng(1),
                                   play.table_objects(env))
    episode, last, stats = play.play_episode(env, obs, targets, cfg)
    env.close()
    assert episode.control_hz == 5.0 and episode.num_steps == 15
    assert episode.frames.shape[0] == 16 and episode.seg.shape[0] == 16
    assert np.array_equal(episode.frames[-1], last.rgb)
    # the EE follows the plan (5 Hz state i is reached after 25 Hz target 5 i - 1)
    err = np.linalg.norm(episode.states[1:, :3] - targets[4::5, :3], axis=1)
    print("tracking error mean / max (m):", err.mean(), err.max())
    assert err.mean() < 0.01 and err.max() < 0.03
    assert stats["robot_seconds"] == pytest.approx(3.0)
