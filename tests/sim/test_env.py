"""The WidowX scene: observations, determinism, randomised resets, controller tracking."""

from __future__ import annotations

import numpy as np
import pytest

from tap_core.errors import SimError
from tap_core.evaluation.protocol import PAPER_SCENARIOS
from tap_core.evaluation.rollout import rollout_env
from tap_core.sim import CATEGORIES, STATE_DIM, TASKS, make_env
from tap_core.sim.controller import WORKSPACE_HIGH


@pytest.fixture(scope="module")
def carrot_env():
    env = make_env("put_carrot_on_plate", seed=0, image_size=64, render_seg=False)
    yield env
    env.close()


def test_observation_layout_and_segmentation() -> None:
    env = make_env("put_carrot_on_plate", seed=0)
    obs = env.reset()
    assert obs.rgb.shape == (128, 128, 3) and obs.rgb.dtype == np.uint8
    assert obs.seg.shape == (128, 128) and obs.seg.dtype == np.uint8
    assert obs.state.shape == (STATE_DIM,) and obs.state.dtype == np.float32
    np.testing.assert_allclose(obs.state[:3], env.ee_pos(), atol=1e-6)
    assert obs.state[6] == pytest.approx(env.gripper_opening()) and obs.state[6] > 0.04  # open
    np.testing.assert_allclose(obs.state[7:], env.joints(), atol=1e-6)
    present = {CATEGORIES[i] for i in np.unique(obs.seg)}
    assert {"table", "arm", "gripper", "target", "other"} <= present
    assert "distractor" not in present
    # the carrot (target) pixels sit where the carrot projects: its colour is orange
    carrot = obs.rgb[obs.seg == CATEGORIES.index("target")].mean(0)
    assert carrot[0] > 150 and carrot[2] < 80
    assert env.render(96, 80).shape == (80, 96, 3)
    env.close()


@pytest.mark.parametrize("scenario", PAPER_SCENARIOS)
def test_a_rollout_env_renders_the_same_rgb_bytes_without_the_segmentation_pass(scenario) -> None:
    """`rollout_env` skips the segmentation pass (a rollout keeps only RGB): the frames, and
    so the policy's actions, must not change with it."""
    perturbation = None if scenario == "standard" else scenario
    envs = [make_env("put_carrot_on_plate", perturbation, seed=4),
            rollout_env("put_carrot_on_plate", perturbation, seed=4)]
    try:
        with_seg, without = (env.reset(seed=4) for env in envs)
        assert with_seg.seg is not None and without.seg is None
        np.testing.assert_array_equal(with_seg.rgb, without.rgb)
        for action in ([0.02, 0.0, -0.01, 0.0, 0.0, 0.1, 0.0], [0.0, -0.02, 0.0, 0.0, 0.0, 0.0, 1.0]):
            (a, _), (b, _) = (env.step(np.array(action)) for env in envs)
            np.testing.assert_array_equal(a.rgb, b.rgb)
            assert not np.array_equal(a.rgb, with_seg.rgb)  # the arm moved in the frame
    finally:
        for env in envs:
            env.close()


@pytest.mark.parametrize("task", sorted(TASKS))
def test_same_seed_same_pixels_and_trajectory(task: str) -> None:
    runs = []
    for _ in range(2):
        env = make_env(task, seed=11, image_size=48)
        frames = [env.reset()]
        rng = np.random.default_rng(3)
        for _ in range(3):
            a = np.r_[rng.uniform(-0.03, 0.03, 3), rng.uniform(-0.1, 0.1, 3), rng.uniform()]
            frames.append(env.step(a)[0])
        runs.append(frames)
        env.close()
    for a, b in zip(*runs, strict=True):
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.seg, b.seg)
        assert np.array_equal(a.state, b.state)


def test_resets_are_randomised_and_reseedable(carrot_env) -> None:
    first = carrot_env.reset(seed=1)
    pos1 = carrot_env.object_pos("carrot")
    carrot_env.reset()
    assert np.linalg.norm(carrot_env.object_pos("carrot") - pos1) > 1e-3
    carrot_env.reset(seed=2)
    assert np.linalg.norm(carrot_env.object_pos("carrot") - pos1) > 1e-3
    again = carrot_env.reset(seed=1)
    assert np.array_equal(first.rgb, again.rgb)
    np.testing.assert_array_equal(carrot_env.object_pos("carrot"), pos1)


def test_free_space_moves_follow_the_command(carrot_env) -> None:
    carrot_env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(12):
        d = rng.uniform(-0.02, 0.02, 3)
        before = carrot_env.ee_pos()
        carrot_env.step(np.r_[d, 0, 0, 0, 1.0])
        assert np.linalg.norm(carrot_env.ee_pos() - before - d) < 0.004
        assert np.linalg.norm(carrot_env.ee_pos() - carrot_env.controller.target_pos) < 0.003
    yaw = carrot_env.ee_yaw()
    carrot_env.step(np.r_[0, 0, 0, 0, 0, 0.3, 1.0])
    assert carrot_env.ee_yaw() - yaw == pytest.approx(0.3, abs=0.02)


def test_targets_are_clipped_to_the_workspace(carrot_env) -> None:
    carrot_env.reset(seed=0)
    for _ in range(10):
        carrot_env.step(np.r_[0, 0, 0.05, 0, 0, 0, 1.0])
    assert carrot_env.controller.target_pos[2] == pytest.approx(WORKSPACE_HIGH[2])
    assert carrot_env.ee_pos()[2] < WORKSPACE_HIGH[2] + 0.003
    z = carrot_env.controller.target_pos[2]
    carrot_env.step(np.r_[0, 0, -1.0, 0, 0, 0, 1.0])  # huge steps are clipped per axis
    assert carrot_env.controller.target_pos[2] == pytest.approx(z - 0.05)
    assert carrot_env.gripper_opening() > 0.045  # command 1 = open
    carrot_env.step(np.r_[0, 0, 0, 0, 0, 0, 0.0])
    assert carrot_env.gripper_opening() < 0.006  # command 0 = closed (on nothing)


@pytest.mark.parametrize("bad", [np.full(7, np.nan), np.zeros(6), [0, 0, 0, 0, 0, np.inf, 1]])
def test_bad_actions_raise(carrot_env, bad) -> None:
    carrot_env.reset(seed=0)
    with pytest.raises(SimError, match="action"):
        carrot_env.step(bad)


def test_unknown_task_and_25hz_control() -> None:
    with pytest.raises(SimError, match="unknown task"):
        make_env("fold_laundry")
    env = make_env("push_pumpkin_left", seed=0, control_hz=25.0, image_size=32)
    env.reset()
    start = env.ee_pos()
    for _ in range(25):  # one second of 25 Hz steps of 4 mm
        obs, info = env.step(np.r_[0.0, 0.004, 0.0, 0, 0, 0, 1.0])
    assert env.n_substeps * 25 == 5 * make_env("push_pumpkin_left", image_size=32).n_substeps
    assert env.ee_pos()[1] - start[1] == pytest.approx(0.1, abs=0.005)
    keys = {"ee_pos", "gripper_opening", "object_pos", "finger_contacts", "roles",
            "pumpkin_out_fraction"}
    assert keys <= set(info.diagnostics)
    assert info.diagnostics["roles"]["pumpkin"] == "target"
    assert not info.done and env.max_steps == 60
