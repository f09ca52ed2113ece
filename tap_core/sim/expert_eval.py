"""How often the scripted experts succeed (`python -m tap_core.cli.expert_eval --episodes 50` prints it).

Episode i of a task uses seed i (the standard scenario unless --scenario is given), the same
seeds `tap collect expert` and the tests use.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from tap_core.errors import ConfigError
from tap_core.sim.env import make_env
from tap_core.sim.experts import make_expert


@dataclass
class ExpertResult:
    """Outcome of one task's expert over a set of seeded episodes."""

    task: str
    episodes: int
    success: float  # share of episodes whose last step is a success ("entire")
    partial: float  # share with a partial success at some step
    mean_steps_to_success: float  # first step at which success held, over successes
    seconds: float


def evaluate_expert(task: str, episodes: int = 50, scenario: str | None = None,
                    noise: float = 0.0, first_seed: int = 0) -> ExpertResult:
    """Run the task's expert for `episodes` seeded episodes (rendering off for speed)."""
    if episodes < 1:
        raise ConfigError(f"episodes={episodes} must be >= 1")
    t0 = time.perf_counter()
    env = make_env(task, scenario, seed=first_seed, render_seg=False)
    wins, partials, firsts = 0, 0, []
    for i in range(episodes):
        obs = env.reset(seed=first_seed + i)
        expert = make_expert(env, noise=noise, seed=first_seed + i)
        first = None
        for _ in range(env.max_steps):
            obs, info = env.step(expert.act(obs))
            if info.success and first is None:
                first = env.t
            if not info.success:
                first = None
        wins += info.success
        partials += info.partial
        if info.success:
            firsts.append(first)
    env.close()
    return ExpertResult(task, episodes, wins / episodes, partials / episodes,
                        float(np.mean(firsts)) if firsts else float("nan"),
                        time.perf_counter() - t0)


