"""How a replay is checked against its trace: the drift of a trace without states (a warning
from 1 mm, a refusal from 1 cm), whether stored states fit the scene, and the policy's
agreement with the stored actions (information, never a refusal)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from tap_core.evaluation.protocol import EXPERT
from tap_core.evaluation.replay.config import ReplayError, ReplayMismatch
from tap_core.evaluation.replay.source import ReplaySource, policy_agent

WARN_M, REFUSE_M = 1e-3, 1e-2  # replays without states: drift from the trace that warns / refuses


class TraceChecker:
    """Compares the env with the trace at each step: the worst deviation, and a refusal from
    `refuse_m` on (infinite for restored states, which are measured, never refused)."""

    def __init__(self, env: Any, trace: Any, name: str, refuse_m: float, why: str) -> None:
        self.env, self.trace, self.name, self.refuse_m, self.why = env, trace, name, refuse_m, why
        self.worst, self.worst_at = 0.0, (0, "end effector")

    def __call__(self, t: int) -> None:
        env, tr = self.env, self.trace
        if t > tr.num_steps:
            raise ReplayMismatch(f"{self.name}: the replay runs past the trace's "
                                 f"{tr.num_steps} steps")
        gaps = {"end effector": np.abs(env.ee_pos() - tr.ee_pos[t]).max()}
        for obj, pos in tr.object_pos.items():
            if obj not in env.obj_body:
                raise ReplayMismatch(f"{self.name}: the trace's object {obj!r} is not in the "
                                     "replayed scene")
            gaps[obj] = np.abs(env.object_pos(obj) - pos[t]).max()
        what, gap = max(gaps.items(), key=lambda kv: kv[1])
        if gap > self.worst:
            self.worst, self.worst_at = float(gap), (t, what)
        if gap >= self.refuse_m:
            raise ReplayMismatch(
                f"{self.name}: at step {t} the {what} is {_mm(gap)} from the stored trace "
                f"(refused from {_mm(self.refuse_m)}): {self.why}")

    def note(self) -> list[str]:
        if self.worst < WARN_M:
            return []
        t, what = self.worst_at
        return [f"this replay simulates the stored actions again and drifts from the recorded "
                f"episode: the {what} is {_mm(self.worst)} off at step {t}"]


def _mm(metres: float) -> str:
    return f"{1e3 * metres:.2g} mm" if metres < 0.1 else f"{metres:.2f} m"


def check_fits(env: Any, trace: Any, name: str) -> None:
    """Refuses stored states that do not fit this scene (other bodies or sizes)."""
    have, want = env.scene_signature(), trace.scene or {}
    diff = [k for k in ("nq", "nv", "na", "nbody", "state_size", "bodies")
            if want.get(k) != have[k]]
    if diff:
        shown = ", ".join(f"{k} {want.get(k)!r} here {have[k]!r}" for k in diff if k != "bodies")
        bodies = "bodies differ" if "bodies" in diff else ""
        raise ReplayMismatch(f"{name}: its stored states do not fit the scene of "
                             f"{trace.task or 'its task'} ({'; '.join(filter(None, [shown, bodies]))}):"
                             " the trace was recorded with another model")


class Agreement:
    """The policy acting on each restored frame beside the stored action: the largest gap."""

    def __init__(self, src: ReplaySource, env: Any) -> None:
        self.actions, self.worst, self.seconds, self.agent = src.trace.actions, 0.0, 0.0, None
        if src.checkpoint == EXPERT:
            self.why = "a scripted expert acted: there is no policy to compare"
        elif self.actions is None:
            self.why = "the trace stores no actions"
        else:
            try:
                self.agent, self.why = policy_agent(src), ""
                self.agent.reset(env)
            except ReplayError as err:
                self.agent, self.why = None, str(err)

    def act(self, t: int, obs: Any) -> None:
        if self.agent is None or t >= len(self.actions):
            return
        t0 = time.perf_counter()
        own = np.asarray(self.agent.act(obs), float)
        self.worst = max(self.worst, float(np.abs(own - self.actions[t]).max()))
        self.seconds += time.perf_counter() - t0

    def note(self) -> tuple[float | None, str]:
        if self.agent is None:
            return None, f"Agreement with the stored actions not measured: {self.why.rstrip('.')}."
        return self.worst, (f"The policy today acts within {self.worst:.1g} of the stored "
                            "actions on these frames.")
