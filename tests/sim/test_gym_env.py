"""Gymnasium wrapper of the sim: registration, spaces, env_checker, seeding, an expert run."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import tap_core.sim.gym_env as gym_env
from tap_core.sim import TASKS, make_expert
from tap_core.sim.gym_env import ACTION_HIGH, ACTION_LOW, gym_id, register_envs

SIZE = 64


def test_every_task_registers_idempotently():
    ids = register_envs()
    assert register_envs() == ids  # a second call changes nothing
    assert ids == [gym_id(t) for t in TASKS]
    assert gym_id("put_carrot_on_plate") == "tap_workbench/PutCarrotOnPlate-v0"
    for env_id in ids:
        spec = gym.spec(env_id)
        assert spec.entry_point == f"{gym_env.__name__}:TapGymEnv"


@pytest.mark.parametrize("task", list(TASKS))
def test_spaces_of_every_task(task):
    env = gym.make(gym_id(task), image_size=SIZE, include_seg=True)
    try:
        obs, info = env.reset(seed=1)
        assert env.observation_space.contains(obs)
        assert obs["rgb"].shape == (SIZE, SIZE, 3) and obs["seg"].shape == (SIZE, SIZE)
        assert obs["state"].dtype == np.float32 and obs["state"].shape == (13,)
        np.testing.assert_array_equal(env.action_space.low, ACTION_LOW)
        np.testing.assert_array_equal(env.action_space.high, ACTION_HIGH)
        assert info["instruction"] == env.unwrapped.sim.instruction != ""
    finally:
        env.close()


@pytest.mark.parametrize("task,seg", [("put_carrot_on_plate", False), ("push_pumpkin_left", True)])
def test_env_checker_passes(task, seg):
    env = gym.make(gym_id(task), image_size=SIZE, include_seg=seg, render_mode="rgb_array")
    try:
        check_env(env.unwrapped, skip_render_check=False)
    finally:
        env.close()


def test_same_seed_same_first_observation_and_perturbation_kwarg():
    a = gym.make(gym_id("lift_block"), image_size=SIZE, perturbation="viewpoint")
    b = gym.make(gym_id("lift_block"), image_size=SIZE, perturbation="viewpoint")
    try:
        oa, _ = a.reset(seed=7)
        ob, _ = b.reset(seed=7)
        np.testing.assert_array_equal(oa["rgb"], ob["rgb"])
        np.testing.assert_array_equal(oa["state"], ob["state"])
        oc, _ = a.reset(seed=8)
        assert not np.array_equal(oa["rgb"], oc["rgb"])
        oa2, _ = a.reset(seed=7)  # the same env again: back to the seed-7 layout
        np.testing.assert_array_equal(oa["rgb"], oa2["rgb"])
    finally:
        a.close()
        b.close()


def test_truncated_at_max_steps_and_bad_kwargs():
    env = gym.make(gym_id("lift_block"), image_size=SIZE, terminate_on_success=False)
    try:
        env.reset(seed=0)
        hold = np.array([0, 0, 0, 0, 0, 0, 1], dtype=np.float32)
        for _ in range(env.unwrapped.max_steps - 1):
            _, reward, terminated, truncated, _ = env.step(hold)
            assert not terminated and not truncated and reward == 0.0
        _, _, terminated, truncated, _ = env.step(hold)
        assert truncated and not terminated
    finally:
        env.close()
    with pytest.raises(ValueError, match="reward"):
        gym.make(gym_id("lift_block"), reward="dense")


def test_expert_reaches_success_through_the_gym_api():
    env = gym.make(gym_id("lift_block"), image_size=SIZE, reward="partial")
    try:
        obs, _ = env.reset(seed=0)
        sim = env.unwrapped.sim
        expert = make_expert(sim)
        terminated = truncated = False
        reward, steps = 0.0, 0
        while not (terminated or truncated):
            action = expert.act(env.unwrapped.last_observation).astype(np.float32)
            action = np.clip(action, ACTION_LOW, ACTION_HIGH)
            obs, reward, terminated, truncated, info = env.step(action)
            assert env.observation_space.contains(obs)
            steps += 1
        assert terminated and info["success"] and reward == 1.0, (steps, info["partial"])
        assert "grasped" in info["diagnostics"]
    finally:
        env.close()
