"""Gymnasium environments over `tap_core.sim.Env`, one id per task.

    import gymnasium as gym
    import tap_core.sim.gym_env  # registers the ids
    env = gym.make("tap_workbench/PutCarrotOnPlate-v0", perturbation="viewpoint")
    obs, info = env.reset(seed=3)        # obs = {"rgb": (H, W, 3) uint8, "state": (13,) float32}
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Ids: "tap_workbench/<CamelCase task name>-v0" for every task in `tap_core.sim.TASKS`
(`gym_id(task)` gives it). Keyword arguments of `gym.make`: perturbation (a Perturbation, a
scenario name or None), image_size, control_hz, include_seg (adds "seg": (H, W) uint8
category ids, see `tap_core.sim.CATEGORIES`), reward ("success": 1.0 once the task is
accomplished, else 0.0; "partial": 1.0 success, 0.5 after a grasp of the target (SIMPLER's
partial success), else 0.0), terminate_on_success, render_mode ("rgb_array") and render_size.

Actions are the env's own units, a Box of 7: dx, dy, dz in [-0.05, 0.05] m; an axis-angle
rotation delta in [-0.35, 0.35] rad per axis (the controller also caps its norm at 0.35);
the gripper command in [0, 1] (1 = open). The controller clips anything outside.

Episode ends: `terminated` when the task succeeds (unless terminate_on_success=False: SIMPLER
judges success at the last step of a fixed-length episode, and the workbench's evaluations do
the same), `truncated` when the task's max_steps are reached without termination.
`info` holds "success", "partial", "instruction", "step" and "diagnostics" (the task's
diagnostic values, as in StepInfo).

Seeding: `reset(seed=s)` resets the wrapped env with `Env.reset(seed=s)`, which reproduces
`make_env(task, perturbation, s).reset()` (the distractor set and scenario variant stay those
chosen when the gym env was made, from `make_seed`, default 0). `reset()` without a seed
continues the env's own layout generator; a first reset without a seed draws the env seed
from gymnasium's `np_random`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from tap_core.constants import CONTROL_HZ, IMAGE_SIZE
from tap_core.errors import ConfigError
from tap_core.sim.env import CATEGORIES, Observation, make_env
from tap_core.sim.robot import STATE_DIM
from tap_core.sim.tasks import TASKS

NAMESPACE = "tap_workbench"
VERSION = 0
MAX_TRANSLATION = 0.05  # m per step per axis (ControllerConfig.max_translation)
MAX_ROTATION = 0.35  # rad per step (ControllerConfig.max_rotation, a norm)
ACTION_LOW = np.array([-MAX_TRANSLATION] * 3 + [-MAX_ROTATION] * 3 + [0.0], dtype=np.float32)
ACTION_HIGH = np.array([MAX_TRANSLATION] * 3 + [MAX_ROTATION] * 3 + [1.0], dtype=np.float32)
REWARDS = ("success", "partial")
# Generous finite bounds of Observation.state (STATE_LAYOUT): EE position (m), EE axis-angle
# (rad, norm <= pi), gripper opening (m), six joint angles (rad).
STATE_LOW = np.array([-1.0] * 3 + [-np.pi] * 3 + [-0.01] + [-2 * np.pi] * 6, dtype=np.float32)
STATE_HIGH = np.array([1.0] * 3 + [np.pi] * 3 + [0.1] + [2 * np.pi] * 6, dtype=np.float32)


def gym_id(task: str) -> str:
    """The gymnasium id of a task: put_carrot_on_plate -> tap_workbench/PutCarrotOnPlate-v0."""
    camel = "".join(part[:1].upper() + part[1:] for part in task.split("_"))
    return f"{NAMESPACE}/{camel}-v{VERSION}"


class TapGymEnv(gym.Env):
    """One task of the WidowX tabletop as a gymnasium.Env (module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, task: str, perturbation=None, *, image_size: int = IMAGE_SIZE,
                 control_hz: float = CONTROL_HZ, include_seg: bool = False, reward: str = "success",
                 terminate_on_success: bool = True, render_mode: str | None = None,
                 render_size: int | None = None, make_seed: int = 0) -> None:
        if task not in TASKS:
            raise ConfigError(f"unknown task {task!r}; registered tasks: {sorted(TASKS)}")
        if reward not in REWARDS:
            raise ConfigError(f"reward={reward!r} must be one of {REWARDS}")
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode={render_mode!r}: only 'rgb_array' is supported")
        if render_size is not None and not (16 <= int(render_size) <= 2048):
            raise ConfigError(f"render_size={render_size} must be in [16, 2048]")
        self.task, self.include_seg, self.reward_mode = task, bool(include_seg), reward
        self.terminate_on_success = bool(terminate_on_success)
        self.render_mode, self.render_size = render_mode, render_size
        self.sim = make_env(task, perturbation, seed=int(make_seed), image_size=image_size,
                            control_hz=control_hz, render_seg=self.include_seg)
        self.metadata = {**self.metadata, "render_fps": control_hz}
        size = self.sim.cfg.image_size
        obs_spaces: dict[str, spaces.Space] = {
            "rgb": spaces.Box(0, 255, (size, size, 3), dtype=np.uint8),
            "state": spaces.Box(STATE_LOW, STATE_HIGH, (STATE_DIM,), dtype=np.float32),
        }
        if self.include_seg:
            obs_spaces["seg"] = spaces.Box(0, len(CATEGORIES) - 1, (size, size), dtype=np.uint8)
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        self.max_steps = self.sim.max_steps
        self.last_observation: Observation | None = None
        self._started = False

    # ----- helpers -----------------------------------------------------------------------------
    def _obs(self, o: Observation) -> dict[str, np.ndarray]:
        out = {"rgb": np.asarray(o.rgb, dtype=np.uint8),
               "state": np.asarray(o.state, dtype=np.float32)}
        if self.include_seg:
            out["seg"] = np.asarray(o.seg, dtype=np.uint8)
        return out

    @property
    def instruction(self) -> str:
        return self.sim.instruction

    # ----- gymnasium API -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            o = self.sim.reset(seed=int(seed))
        elif not self._started:
            o = self.sim.reset(seed=int(self.np_random.integers(0, 2**31 - 1)))
        else:
            o = self.sim.reset()
        self._started = True
        self.last_observation = o
        info = {"success": False, "partial": False, "instruction": self.sim.instruction,
                "step": 0, "seed": self.sim.seed}
        return self._obs(o), info

    def step(self, action):
        if not self._started:
            raise gym.error.ResetNeeded("call reset() before step()")
        o, si = self.sim.step(np.asarray(action, dtype=np.float64))
        self.last_observation = o
        success, partial = bool(si.success), bool(si.partial)
        if self.reward_mode == "success":
            reward = float(success)
        else:
            reward = 1.0 if success else (0.5 if partial else 0.0)
        terminated = success and self.terminate_on_success
        truncated = bool(si.done) and not terminated
        info = {"success": success, "partial": partial, "instruction": self.sim.instruction,
                "step": self.sim.t, "diagnostics": si.diagnostics}
        return self._obs(o), reward, terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self.render_size is not None:
            return self.sim.render(width=self.render_size, height=self.render_size)
        if self.last_observation is None or self.last_observation.rgb is None:
            size = self.sim.cfg.image_size
            return np.zeros((size, size, 3), dtype=np.uint8)
        return np.asarray(self.last_observation.rgb, dtype=np.uint8).copy()

    def close(self) -> None:
        self.sim.close()


def register_envs() -> list[str]:
    """Register a gymnasium id for every task in TASKS (idempotent); returns the ids."""
    ids = []
    for task in TASKS:
        env_id = gym_id(task)
        ids.append(env_id)
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point=f"{__name__}:TapGymEnv", kwargs={"task": task},
                     disable_env_checker=False)
    return ids


register_envs()

__all__ = ["TapGymEnv", "gym_id", "register_envs", "ACTION_LOW", "ACTION_HIGH", "NAMESPACE"]
