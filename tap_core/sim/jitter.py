"""Another machine's physics on this one: a seeded last-bit perturbation after every physics step.

MuJoCo's contact dynamics grow a difference in the last bits of the state into millimetres within
tens of steps, so a CPU that rounds otherwise replays the same actions to other positions. With
`TAP_PHYSICS_JITTER=1e-9` every physics step is followed by multiplying qpos and qvel by
(1 + 1e-9 * N(0, 1)), drawn from the environment's own generator: the same scene, another last
bit, as another CPU would give. Off (0) by default; `.ci/run` turns it on for the tests that run
as another machine (docs/development.md).
"""

from __future__ import annotations

import math
import os

import mujoco
import numpy as np

from tap_core.errors import ConfigError

JITTER_VAR = "TAP_PHYSICS_JITTER"
MAX_JITTER = 1e-3  # relative; beyond this it is no longer rounding but a different scene


def jitter_scale() -> float:
    """The relative jitter named by `TAP_PHYSICS_JITTER` (0 when unset)."""
    raw = os.environ.get(JITTER_VAR, "").strip()
    if not raw:
        return 0.0
    try:
        scale = float(raw)
    except ValueError:
        raise ConfigError(f"{JITTER_VAR}={raw!r} is not a number (try 1e-9)") from None
    if not (math.isfinite(scale) and 0.0 <= scale <= MAX_JITTER):
        raise ConfigError(f"{JITTER_VAR}={raw!r} must be a relative size in [0, {MAX_JITTER:g}]"
                          " (try 1e-9)")
    return scale


class PhysicsStepper:
    """Steps one model's physics, jittered after every step when the switch is on."""

    def __init__(self, model: mujoco.MjModel, scale: float, seed: int) -> None:
        self.model, self.scale = model, scale
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 2])  # apart from the task's and the env's draws

    def step(self, data: mujoco.MjData, nstep: int) -> None:
        if not self.scale:
            mujoco.mj_step(self.model, data, nstep=nstep)
            return
        for _ in range(nstep):
            mujoco.mj_step(self.model, data)
            data.qpos *= 1.0 + self.scale * self.rng.standard_normal(data.qpos.shape)
            data.qvel *= 1.0 + self.scale * self.rng.standard_normal(data.qvel.shape)
