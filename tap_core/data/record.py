"""Recording an episode: reset is the caller's, then act, step and keep what was observed.

Every producer of trajectories (random play, scripted experts, evaluation rollouts, the
attention page's live episodes) runs this one loop, so frames, segmentation, states and
actions line up the same way everywhere: T actions, T+1 observations.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from tap_core.sim import Env, Observation, StepInfo


class Agent(Protocol):
    """Anything that picks an action from an observation (policies, experts, play scripts)."""

    def act(self, obs: Observation) -> np.ndarray: ...


@dataclass
class Recording:
    """What `record_episode` kept, step by step (index 0 is the reset observation)."""

    frames: list[np.ndarray] = field(default_factory=list)  # (H, W, 3) uint8 each
    segs: list[np.ndarray | None] = field(default_factory=list)  # (H, W) category ids
    states: list[np.ndarray] = field(default_factory=list)  # proprio state
    actions: list[np.ndarray] = field(default_factory=list)  # (7,) env units, as the env got them
    info: StepInfo | None = None  # the last step's outcome
    obs: Observation | None = None  # the last observation

    def arrays(self) -> dict[str, np.ndarray | None]:
        """frames, actions, states and seg stacked, as `Episode` takes them."""
        return {
            "frames": np.stack(self.frames),
            "actions": np.stack(self.actions),
            "states": np.stack(self.states),
            "seg": None if self.segs[0] is None else np.stack(self.segs),
        }


def record_episode(
    env: Env,
    agent: Agent,
    obs: Observation,
    *,
    steps: int,
    until: Callable[[StepInfo], bool] | None = None,
    on_step: Callable[[int, np.ndarray, StepInfo], None] | None = None,
    render: Callable[[int], bool] | None = None,
    dtype: type | None = None,
) -> Recording:
    """Run `agent` from `obs` for at most `steps` steps, stopping after a step where
    `until(info)` holds. `on_step(t, action, info)` sees every step (t counts from 1).
    `render(t)` chooses which steps render; an unrendered step repeats the last frame.
    With `dtype` the agent's action is cast before the env sees it."""
    rec = Recording(frames=[obs.rgb], segs=[obs.seg], states=[obs.state], obs=obs)
    for t in range(1, steps + 1):
        action = agent.act(obs)
        if dtype is not None:
            action = np.asarray(action, dtype=dtype)
        if render is None:
            obs, info = env.step(action)
        else:
            obs, info = env.step(action, render=render(t))
        rendered = obs.rgb is not None
        rec.frames.append(obs.rgb if rendered else rec.frames[-1])
        rec.segs.append(obs.seg if rendered else rec.segs[-1])
        rec.states.append(obs.state)
        rec.actions.append(action)
        rec.info, rec.obs = info, obs
        if on_step is not None:
            on_step(t, action, info)
        if until is not None and until(info):
            break
    return rec
