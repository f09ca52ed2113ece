"""Scripted experts: a teleoperator-like state machine per task, acting at the control rate.

An expert sees the scene (object poses through the env's named queries) the way a human
teleoperator does, moves the commanded pose as a teleoperation device would, and sends the same 7-D delta-EE actions a policy would: it moves the
gripper towards the current phase's goal by at most `max_step` per step, turns it towards a
top-down pose whose closing axis lies across the object, and opens or closes the gripper.
Optional Gaussian noise on the translation and rotation imitates a human's jitter. A failed
grasp (object not lifted) sends the pick-and-place experts back to the approach phase.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tap_core.errors import ConfigError
from tap_core.sim.controller import mat_to_rotvec
from tap_core.sim.env import Env
from tap_core.sim.objects import TASK_OBJECTS
from tap_core.sim.robot import TOP_DOWN
from tap_core.sim.tasks import LiftBlock, PickPlaceTask, PushPumpkin

OPEN, CLOSED = 1.0, 0.0
MIN_GRASP_Z = 0.013  # m, EE height at which the pad tips stay 3 mm above the table


@dataclass
class ExpertConfig:
    """Settings shared by the scripted experts."""

    noise: float = 0.0  # scale of human-like jitter: 1.0 = 1 cm / 0.03 rad std per step
    max_step: float = 0.04  # m of EE motion commanded per step at most
    hover: float = 0.07  # m above the object's centre for the approach
    carry_z: float = 0.11  # m EE height while carrying
    tol: float = 0.007  # m: a goal is reached when the EE is this close

    def __post_init__(self) -> None:
        if not np.isfinite(self.noise) or self.noise < 0:
            raise ConfigError(f"expert noise={self.noise} must be a finite number >= 0")
        if not 0 < self.max_step <= 0.05:
            raise ConfigError(f"max_step={self.max_step} must be in (0, 0.05] m")


def _yaw_rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ TOP_DOWN


def _closest_yaw(desired: float, current: float, period: float = np.pi) -> float:
    """The yaw equal to `desired` modulo `period` nearest to `current`."""
    return current + (desired - current + period / 2) % period - period / 2


class Expert:
    """Base scripted expert: phase bookkeeping and the move-towards-a-goal action."""

    def __init__(self, env: Env, cfg: ExpertConfig, seed: int = 0) -> None:
        self.env, self.cfg = env, cfg
        self.rng = np.random.default_rng(seed)
        self.phase, self.phase_steps, self.finished = "start", 0, False
        self._episode_t = -1
        self.yaw = 0.0

    def _set(self, phase: str) -> None:
        self.phase, self.phase_steps = phase, 0

    def _move(self, goal: np.ndarray, grip: float) -> np.ndarray:
        # Like a teleoperator's input device, deltas move the commanded pose (the controller's
        # target), which the arm then tracks; goals come from the observed scene.
        env, cfg = self.env, self.cfg
        delta = goal - env.controller.target_pos
        norm = np.linalg.norm(delta)
        if norm > cfg.max_step:
            delta *= cfg.max_step / norm
        rot = mat_to_rotvec(_yaw_rot(self.yaw) @ env.controller.target_rot.T)
        if cfg.noise > 0:
            delta = delta + self.rng.normal(0.0, 0.01 * cfg.noise, 3)
            rot = rot + self.rng.normal(0.0, 0.03 * cfg.noise, 3)
        return np.concatenate([delta, rot, [grip]]).astype(np.float32)

    def _near(self, goal: np.ndarray, tol: float | None = None) -> bool:
        return bool(np.linalg.norm(goal - self.env.ee_pos()) < (tol or self.cfg.tol))

    def act(self, obs=None) -> np.ndarray:
        """The next 7-D action (restarts its script when the env has been reset)."""
        if self.env.t == 0 and self._episode_t != 0 or self.env.t < self._episode_t:
            self.phase, self.phase_steps, self.finished = "start", 0, False
        self._episode_t = self.env.t
        action = self._act()
        self.phase_steps += 1
        return action

    def _act(self) -> np.ndarray:
        raise NotImplementedError


class PickPlaceExpert(Expert):
    """Approach, descend, close, lift, carry, lower, release, retreat (and lift-only)."""

    def __init__(self, env: Env, cfg: ExpertConfig, seed: int = 0) -> None:
        super().__init__(env, cfg, seed)
        task = env.task
        self.source = task.source
        self.destination = getattr(task, "destination", None)
        self.z_gap = getattr(task, "z_gap", 0.02)

    def _grasp_goal(self) -> np.ndarray:
        p = self.env.object_pos(self.source)
        return np.array([p[0], p[1], max(p[2], MIN_GRASP_Z)])

    def _release_goal(self) -> np.ndarray:
        d = self.env.object_pos(self.destination)
        top = TASK_OBJECTS[self.destination].half_extents[2]
        if self.destination == "basket":
            top = 0.05  # clear the walls
        z = d[2] + top + TASK_OBJECTS[self.source].half_extents[2] + 0.012
        return np.array([d[0], d[1], max(z, MIN_GRASP_Z)])

    def _act(self) -> np.ndarray:
        action = self._pick()
        return action if action is not None else self._place()

    def _pick(self) -> np.ndarray | None:
        """Phases start .. lift (and hold, for lift-only tasks); None once carrying."""
        env, cfg = self.env, self.cfg
        if self.phase == "start":
            self.yaw = _closest_yaw(env.object_yaw(self.source), env.ee_yaw())
            self._set("approach")
        if self.phase == "approach":
            goal = self._grasp_goal() + [0, 0, cfg.hover]
            if self._near(goal, 0.015) and abs(env.ee_yaw() - self.yaw) < 0.15:
                self._set("descend")
            else:
                return self._move(goal, OPEN)
        if self.phase == "descend":
            goal = self._grasp_goal()
            if self._near(goal) or self.phase_steps > 8:
                self._set("close")
            else:
                return self._move(goal, OPEN)
        if self.phase == "close":
            if self.phase_steps >= 2:
                self._set("lift")
            else:
                return self._move(self._grasp_goal(), CLOSED)
        lift = np.array([*env.ee_pos()[:2], cfg.carry_z])
        if self.phase == "lift":
            if self.phase_steps >= 2 and not env.grasped(self.source):
                self._set("start")  # slipped: try again
                return self._move(env.ee_pos() + [0, 0, 0.03], OPEN)
            if env.ee_pos()[2] > cfg.carry_z - 0.02:
                self._set("carry" if self.destination else "hold")
            else:
                return self._move(lift, CLOSED)
        if self.phase == "hold":
            if not env.grasped(self.source):
                self._set("start")
                return self._move(env.ee_pos() + [0, 0, 0.02], OPEN)
            self.finished = True
            return self._move(lift, CLOSED)
        return None

    def _place(self) -> np.ndarray:
        """Phases carry, lower, release, retreat."""
        env, cfg = self.env, self.cfg
        if self.phase in ("carry", "lower") and not env.grasped(self.source):
            self._set("start")  # dropped on the way: pick it up again
            return self._move(env.ee_pos() + [0, 0, 0.02], OPEN)
        if self.phase == "carry":
            goal = self._release_goal()
            above = np.array([goal[0], goal[1], max(cfg.carry_z, goal[2])])
            if np.linalg.norm(above[:2] - env.ee_pos()[:2]) < 0.012:
                self._set("lower")
            else:
                return self._move(above, CLOSED)
        if self.phase == "lower":
            goal = self._release_goal()
            if self._near(goal, 0.01) or self.phase_steps > 5:
                self._set("release")
            else:
                return self._move(goal, CLOSED)
        if self.phase == "release":
            if self.phase_steps >= 2:
                self._set("retreat")
                self.retreat_goal = env.ee_pos() + [0, 0, 0.06]
            else:
                return self._move(env.ee_pos(), OPEN)
        self.finished = self.finished or self._near(self.retreat_goal, 0.015)
        return self._move(self.retreat_goal, OPEN)


class PushExpert(Expert):
    """Close the gripper into a paddle, drop beside the pumpkin, push it past the edge.

    The push runs along the task's `axis` (1 = y for left / right, 0 = x for forward / back)."""

    push_z = 0.022  # m EE height while pushing (pad tips 1.2 cm above the table)

    def _act(self) -> np.ndarray:
        env, task = self.env, self.env.task
        s, axis = task.direction, getattr(task, "axis", 1)
        u = np.zeros(3)
        u[axis] = s  # unit vector of the push
        r = TASK_OBJECTS["pumpkin"].half_extents[0]
        p = env.object_pos("pumpkin")
        if self.phase == "start":
            self.yaw = _closest_yaw(0.0 if axis == 1 else np.pi / 2, env.ee_yaw())
            self._set("approach")
        behind = p - u * (r + 0.03)
        if self.phase == "approach":
            goal = np.array([behind[0], behind[1], 0.08])
            if self._near(goal, 0.012):
                self._set("descend")
            else:
                return self._move(goal, CLOSED)
        if self.phase == "descend":
            goal = np.array([behind[0], behind[1], self.push_z])
            if self._near(goal, 0.008) or self.phase_steps > 6:
                self._set("push")
            else:
                return self._move(goal, CLOSED)
        if self.phase == "push":
            if task.pumpkin_out_fraction(env) >= 0.95 or self.phase_steps > 25:
                self._set("retreat")
                self.retreat_goal = env.ee_pos() - u * 0.02 + [0, 0, 0.07]
            else:
                goal = np.array([p[0], p[1], self.push_z])
                goal[axis] = task.edge + s * (r + 0.01) - s * (r + 0.008)
                return self._move(goal, CLOSED)
        self.finished = self._near(self.retreat_goal, 0.015)
        return self._move(self.retreat_goal, CLOSED)


def make_expert(env: Env, noise: float = 0.0, seed: int = 0) -> Expert:
    """The scripted expert of the env's task (noise: jitter scale, see ExpertConfig)."""
    cfg = ExpertConfig(noise=noise)
    if isinstance(env.task, PushPumpkin):
        return PushExpert(env, cfg, seed)
    if isinstance(env.task, PickPlaceTask | LiftBlock):
        return PickPlaceExpert(env, cfg, seed)
    raise ConfigError(f"no scripted expert for task {env.task.name!r}")
