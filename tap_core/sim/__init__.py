"""MuJoCo WidowX 250 tabletop: tasks, delta-EE controller, scripted experts, perturbations.

Usage::

    from tap_core.sim import make_env, make_expert
    env = make_env("put_carrot_on_plate", "viewpoint", seed=3)
    obs = env.reset()
    expert = make_expert(env)
    for _ in range(env.max_steps):
        obs, info = env.step(expert.act(obs))
"""

import os

# Software EGL (Mesa llvmpipe) rasterises a 128x128 frame fastest on the calling thread, and
# parallel collection runs one process per core: default to one llvmpipe thread.
os.environ.setdefault("LP_NUM_THREADS", "1")

from tap_core.sim.env import CATEGORIES, Env, Observation, StepInfo, make_env
from tap_core.sim.experts import Expert, make_expert
from tap_core.sim.other_tasks import OTHER_TASKS  # registers the task-irrelevant tasks
from tap_core.sim.perturb import (
    SCENARIOS,
    Perturbation,
    Scenario,
    level_perturbation,
    scenario_perturbation,
)
from tap_core.sim.robot import STATE_DIM, STATE_LAYOUT
from tap_core.sim.tasks import (
    SHARED_SCENE,
    SHARED_SCENE_TASKS,
    TASKS,
    Task,
    other_instructions,
    task_class,
)
from tap_core.sim.visuals import Visuals, sample_visuals

__all__ = [
    "other_instructions",
    "CATEGORIES", "STATE_DIM", "STATE_LAYOUT", "Env", "Observation", "StepInfo", "make_env",
    "Expert", "make_expert", "SCENARIOS", "Perturbation", "Scenario", "level_perturbation",
    "scenario_perturbation", "TASKS", "SHARED_SCENE", "SHARED_SCENE_TASKS", "task_class", "Task",
    "OTHER_TASKS", "Visuals", "sample_visuals",
]
