"""A user's own policy module, as `callable:tests.evaluation.user_policy:load@0.01` names it."""

from __future__ import annotations

import numpy as np


def load(arg: str | None = None):
    """A policy that pushes +x by `arg` metres per step, gripper open."""
    dx = float(arg or 0.0)

    def act(rgb, instruction=None, next_obs=None):
        out = np.zeros((len(rgb), 7), dtype=np.float32)
        out[:, 0], out[:, 6] = dx, 1.0
        return out

    act.conditioning = frozenset({"instruction"})
    return act
