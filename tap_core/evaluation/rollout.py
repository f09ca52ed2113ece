"""One trial: an agent acts in a seeded env; the result is stored as a row, a trace and a video."""

from __future__ import annotations

import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tap_core.data.record import record_episode
from tap_core.data.trace import TraceRecorder, save_trace
from tap_core.errors import ConfigError
from tap_core.evaluation.protocol import EXPERT, Job, checkpoint_stamp
from tap_core.failures.suggest import suggest
from tap_core.sim import make_env, make_expert
from tap_core.sim.perturb import Perturbation
from tap_core.video import write_mp4


# ----------------------------------------------------------------------------- agents
class PolicyAgent:
    """A policy acting on (frame, instruction): a Stage 2 / BC checkpoint path, or any
    `KIND:PATH` policy spec (see tap_core.policies) that reads an instruction."""

    def __init__(self, path: str):
        # the policies package is slow to import: only agents that act pay for it
        from tap_core.policies import (  # heavy: torch
            INSTRUCTION,
            NativePolicy,
            PolicyRef,
            load_policy,
        )

        spec = PolicyRef.parse(path).spec
        self.policy = load_policy(path) if spec else NativePolicy.from_checkpoint(path)
        if not INSTRUCTION <= self.policy.conditioning:
            raise ConfigError(f"{path} is a {'/'.join(sorted(self.policy.conditioning))} "
                              "policy; only Stage 2 / behaviour-cloning checkpoints act from an "
                              "instruction")

    def reset(self, env) -> None:
        self.instruction = env.instruction
        # a policy that acts in chunks or reads the state offers an actor per episode
        start = getattr(self.policy, "episode", None)
        self.actor = start(env.instruction) if start is not None else None

    def act(self, obs) -> np.ndarray:
        if self.actor is not None:
            return np.asarray(self.actor.act(obs), dtype=np.float64)
        action = self.policy.predict(obs.rgb[None], instruction=[self.instruction])
        return np.asarray(action[0], dtype=np.float64)


class ExpertAgent:
    """The task's scripted expert (the ceiling)."""

    def reset(self, env) -> None:
        self.expert = make_expert(env)

    def act(self, obs) -> np.ndarray:
        return self.expert.act(obs)


_CACHED: OrderedDict[tuple[str, float], Any] = OrderedDict()
KEEP_AGENTS = 2  # a side-by-side run holds two; a 3B VLA is several GB each


def cached_agent(path: str):
    """`make_agent(path)`, kept per file version (`checkpoint_stamp`) for the pages' repeated
    runs and replays; the least recently used beyond KEEP_AGENTS is dropped."""
    key = (path, checkpoint_stamp(path))
    if key not in _CACHED:
        _CACHED[key] = make_agent(path)
        while len(_CACHED) > KEEP_AGENTS:
            _CACHED.popitem(last=False)
    _CACHED.move_to_end(key)
    return _CACHED[key]


def make_agent(path: str):
    return ExpertAgent() if path == EXPERT else PolicyAgent(path)


@dataclass
class Rollout:
    """What one episode produced."""

    frames: np.ndarray  # (T+1, H, W, 3) uint8
    actions: np.ndarray  # (T, 7)
    trace: Any  # tap_core.data.trace.Trace
    success: bool
    partial: bool
    final_poses: dict[str, list[float]]


def rollout_env(task: str, perturbation=None, seed: int = 0):
    """The env a rollout runs in: `make_env` without the segmentation pass, which a rollout
    never reads; the RGB frames are the same bytes without it (its cost: docs/benchmarks.md,
    "Rollouts without segmentation")."""
    return make_env(task, perturbation, seed=seed, render_seg=False)


def rollout(env, agent, seed: int, on_step: Callable[[int, int], None] | None = None) -> Rollout:
    """Run one episode of `agent` in `env` (a `rollout_env`) from reset(seed) to the task's
    step limit."""
    obs = env.reset(seed=seed)
    agent.reset(env)
    recorder = TraceRecorder(env.task.name, env.instruction, env.cfg.control_hz)
    recorder.start(env.diagnostics(), env.physics_state(), env.scene_signature())

    def step(t: int, action: np.ndarray, info) -> None:
        recorder.step(action, info.diagnostics, env.physics_state())
        if on_step:
            on_step(t, env.max_steps)

    rec = record_episode(env, agent, obs, steps=env.max_steps, until=lambda info: info.done,
                         on_step=step)
    info = rec.info
    poses = {k: np.round(v, 4).tolist() for k, v in info.diagnostics["object_pos"].items()}
    return Rollout(np.stack(rec.frames), np.array(rec.actions), recorder.finish(seed=seed),
                   bool(info.success), bool(info.partial), poses)


# ----------------------------------------------------------------------------- workers
_AGENTS: dict[str, Any] = {}


_ENVS: dict[tuple, Any] = {}


def init_worker() -> None:
    """Set up an evaluation worker process: one torch thread, and an exit when the parent goes."""
    import torch  # heavy: torch

    torch.set_num_threads(1)  # one process per core: no thread oversubscription
    exit_with_parent()


_WATCHING_PID: int | None = None  # the process whose watcher runs (a fork has none of it)


def exit_with_parent(poll_s: float = 1.0) -> None:
    """Ends this worker process soon after its parent dies (a killed `tap evaluate` or app
    leaves no orphans rolling out): a daemon thread watches the parent's pid. A forked child
    inherits the flag but not the thread, so the flag names the process it was set in."""
    global _WATCHING_PID
    if _WATCHING_PID == os.getpid():
        return
    _WATCHING_PID, parent = os.getpid(), os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def run_job(job: Job, out_dir: str, keep_videos: str) -> dict[str, Any]:
    """Run one job in this process; returns the row for the results store."""
    if job.checkpoint not in _AGENTS:
        _AGENTS[job.checkpoint] = make_agent(job.checkpoint)
    # One env per thread (an EGL context is current in the thread that made it) and per
    # compiled structure: a seeded distractor count draws its set from the trial's seed, so
    # every model meets the identical scene whichever worker runs the trial.
    pert = Perturbation(**job.perturbation)
    key = (threading.get_ident(), job.task, repr(sorted(job.perturbation.items())),
           pert.distractor_names(job.seed))
    if key not in _ENVS:
        _ENVS[key] = rollout_env(job.task, pert, seed=job.seed)
    t0 = time.perf_counter()
    result = rollout(_ENVS[key], _AGENTS[job.checkpoint], job.seed)
    return record(job, result, out_dir, keep_videos,
                  {"wall_s": round(time.perf_counter() - t0, 2)})


def record(job: Job, result: Rollout, out_dir: str | Path, keep_videos: str = "failures",
           extras: dict | None = None) -> dict[str, Any]:
    """Save a rollout's trace (and video, per keep_videos) under out_dir; returns its
    results-store row. Paths are relative to out_dir's parent (the store's folder)."""
    out, root = Path(out_dir), Path(out_dir).parent
    stem = f"{job.model}/{job.task}/{job.scenario}/trial{job.trial:03d}-{job.uid[:8]}"
    trace_path = save_trace(result.trace, out / "traces" / f"{stem}.npz")
    video = None
    if keep_videos == "all" or (keep_videos == "failures" and not result.success):
        video = write_mp4(out / "videos" / f"{stem}.mp4", result.frames)
    return dict(
        uid=job.uid, model=job.model, checkpoint=job.checkpoint, task=job.task,
        scenario=job.scenario, seed=job.seed, trial=job.trial, success=result.success,
        partial=result.partial, steps=len(result.actions), instruction=result.trace.instruction,
        video=None if video is None else str(video.relative_to(root)),
        trace=str(Path(trace_path).relative_to(root)),
        suggestion=None if result.success else suggest(result.trace).to_dict(),
        extras={"final_poses": result.final_poses, "perturbation": job.perturbation,
                **(extras or {})},
    )
