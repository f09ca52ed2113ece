"""A stored episode shown again: its stored states restored and rendered from the policy
camera and the close-up (no physics step and no policy call decide what is shown), or, for a
trace without states, its stored actions (version 2) or its policy (version 1) driven through
the simulator and checked against the trace."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from tap_core.evaluation.replay.checks import REFUSE_M, Agreement, TraceChecker, check_fits
from tap_core.evaluation.replay.config import (
    NotReplayable,
    Progress,
    ReplayConfig,
    ReplayError,
    ReplayMismatch,
)
from tap_core.evaluation.replay.source import ReplaySource, policy_agent
from tap_core.evaluation.rollout import rollout, rollout_env
from tap_core.sim import make_env
from tap_core.sim.overlays import FrameFacts, Overlays, draw
from tap_core.sim.render import FrameRenderer, release_gl
from tap_core.sim.views import CLOSEUP, POLICY_CAMERA, CloseupCamera, View


@dataclass
class ObjectTrack:
    """One object over the replay, for the 3D recording."""

    role: str  # target | other | distractor
    pos: np.ndarray  # (T+1, 3) box centre, world m
    quat: np.ndarray  # (T+1, 4) body orientation, w x y z
    half_size: np.ndarray  # (3,) box half extents in the body frame, m


@dataclass
class Replay:
    """What a replay rendered and what it checked (index 0 is the state after reset)."""

    uid: str
    size: int
    frames: dict[str, np.ndarray]  # camera -> (T+1, S, S, 3) uint8
    segs: dict[str, np.ndarray | None]  # camera -> (T+1, S, S) category ids, or None
    views: dict[str, list[View]]  # camera -> the pinhole view of each frame
    actions: np.ndarray  # (T, 7) the actions the env got
    ee_pos: np.ndarray  # (T+1, 3)
    gripper_opening: np.ndarray  # (T+1,) m
    objects: dict[str, ObjectTrack]
    control_hz: float
    mode: str  # "restored states", or without states "stored actions" / "policy" (simulated)
    max_deviation: float  # largest EE / object deviation from the trace, m
    agreement: float | None = None  # largest |policy today - stored action|, env units
    notes: list[str] = field(default_factory=list)  # what a viewer should know (agreement)
    warnings: list[str] = field(default_factory=list)  # drift from the trace of 1 mm or more
    timings: dict[str, float] = field(default_factory=dict)  # seconds: simulate, render
    observations: np.ndarray | None = None  # (T+1, H, W, 3) what the policy saw (128 px)
    states: np.ndarray | None = None  # (T+1, S) proprio state

    @property
    def num_frames(self) -> int:
        """T+1."""
        return int(self.ee_pos.shape[0])



class StoredActions:
    """Drives a trace's stored actions (a version-2 trace replayed without states)."""

    def __init__(self, actions: np.ndarray) -> None:
        self.actions, self.t = actions, 0

    def reset(self, env: Any) -> None:
        self.t = 0

    def act(self, obs: Any) -> np.ndarray:
        if self.t >= len(self.actions):
            raise ReplayMismatch(f"the replay runs past the {len(self.actions)} stored actions")
        self.t += 1
        return self.actions[self.t - 1].copy()



class _Shots:
    """Renders the replay cameras at each step and keeps the world state for 3D."""

    def __init__(self, env: Any, cfg: ReplayConfig, target: str | None) -> None:
        self.env, self.cfg, self.target = env, cfg, target
        self.renderer = FrameRenderer(env.model, cfg.size, POLICY_CAMERA, cfg.segmentation)
        self.closeup = CloseupCamera()
        self.frames = {c: [] for c in cfg.cameras}
        self.segs = {c: [] for c in cfg.cameras}
        self.views = {c: [] for c in cfg.cameras}
        self.ee, self.opening, self.obj_pos, self.obj_quat = [], [], [], []
        self.observations, self.states = [], []
        self.render_s = self.policy_s = 0.0
        self.agreement: float | None = None  # set by _restore when the policy was compared

    def take(self, obs: Any) -> None:
        env = self.env
        t0 = time.perf_counter()
        for cam in self.cfg.cameras:
            camera = None
            if cam == CLOSEUP:
                aim = env.object_pos(self.target) if self.target else env.ee_pos()
                camera = self.closeup.aim(env.ee_pos(), aim)
            rgb, seg = self.renderer.render(env.data, env.seg_lut, camera)
            self.frames[cam].append(rgb)
            self.segs[cam].append(seg)
            self.views[cam].append(self.renderer.view())
        self.render_s += time.perf_counter() - t0
        self.observations.append(obs.rgb)
        self.states.append(obs.state)
        self.ee.append(env.ee_pos())
        self.opening.append(env.gripper_opening())
        self.obj_pos.append([env.data.xpos[env.obj_body[n]].copy() for n in env.obj_names])
        self.obj_quat.append([env.data.xquat[env.obj_body[n]].copy() for n in env.obj_names])

    def close(self) -> None:
        self.renderer.close()


def _box(model: Any, body: int) -> tuple[np.ndarray, np.ndarray]:
    """(centre offset, half extents) of a body's geoms, as a box in the body frame."""
    corners = []
    for g in np.nonzero(model.geom_bodyid == body)[0]:
        centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        mat = np.empty(9)
        mujoco.mju_quat2Mat(mat, model.geom_quat[g])
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        local = centre + signs * half
        corners.append(local @ mat.reshape(3, 3).T + model.geom_pos[g])
    pts = np.concatenate(corners) if corners else np.zeros((1, 3))
    low, high = pts.min(0), pts.max(0)
    return (low + high) / 2, (high - low) / 2


def _tracks(env: Any, shots: _Shots) -> dict[str, ObjectTrack]:
    """Per-object box poses over the replay."""
    pos, quat = np.array(shots.obj_pos), np.array(shots.obj_quat)  # (T+1, k, 3 / 4)
    tracks = {}
    for k, name in enumerate(env.obj_names):
        offset, half = _box(env.model, env.obj_body[name])
        centres = np.empty_like(pos[:, k])
        for t in range(len(pos)):
            mat = np.empty(9)
            mujoco.mju_quat2Mat(mat, quat[t, k])
            centres[t] = pos[t, k] + mat.reshape(3, 3) @ offset
        tracks[name] = ObjectTrack(env.roles[name], centres, quat[:, k], half)
    return tracks


def _restore(env: Any, src: ReplaySource, cfg: ReplayConfig, obs: Any, shots: _Shots,
             check: TraceChecker, progress: Progress | None) -> tuple[np.ndarray, list[str]]:
    """Restore and render every stored state; the policy's agreement measured beside it."""
    states, total = src.trace.states, src.trace.num_steps
    agreement = Agreement(src, env) if cfg.agreement else None
    for t in range(total + 1):
        if t:
            obs = env.restore(states[t])
        else:  # the reset's own frame keeps the sensor-noise draws in step; its state is stored
            env.restore(states[0], render=False)
        check(t)
        shots.take(obs)
        if agreement is not None:
            agreement.act(t, obs)
        if progress is not None and t:
            progress(t, total)
    notes = []
    if agreement is not None:
        value, note = agreement.note()
        shots.agreement, shots.policy_s = value, agreement.seconds
        notes.append(note)
    return src.trace.actions, notes


def _resimulate(env: Any, src: ReplaySource, obs: Any, shots: _Shots, check: TraceChecker,
                progress: Progress | None) -> tuple[np.ndarray, list[str]]:
    """A trace without states: drive its stored actions (or its policy) through the physics."""
    tr = src.trace
    agent = StoredActions(tr.actions) if tr.actions is not None else policy_agent(src)
    agent.reset(env)
    check(0)
    shots.take(obs)
    actions = []
    for t in range(1, env.max_steps + 1):
        actions.append(np.asarray(agent.act(obs), float))
        obs, info = env.step(actions[-1])
        check(t)
        shots.take(obs)
        if progress is not None:
            progress(t, tr.num_steps)
        if info.done:
            break
    return np.array(actions).reshape(-1, 7), []


def simulate(src: ReplaySource, cfg: ReplayConfig | None = None,
             progress: Progress | None = None) -> Replay:
    """Show the episode again: restore and render its stored states, or, for a trace without
    states, simulate its stored actions (or its policy) and check them against the trace."""
    cfg = cfg or ReplayConfig()
    name = f"episode {src.episode_id if src.episode_id is not None else src.uid}"
    restoring = src.trace.states is not None
    t0 = time.perf_counter()
    env = make_env(src.task, src.perturbation, seed=src.seed)
    target = next((n for n, r in env.roles.items() if r == "target"), None)
    shots = None
    try:
        if restoring:
            check_fits(env, src.trace, name)
        obs = env.reset(seed=src.seed)
        shots = _Shots(env, cfg, target)
        if restoring:  # measured, never refused: the scene signature decides what fits
            check = TraceChecker(env, src.trace, name, float("inf"), "")
            actions, notes = _restore(env, src, cfg, obs, shots, check, progress)
            mode = "restored states"
        else:
            check = TraceChecker(env, src.trace, name, REFUSE_M, "the physics or the policy changed "
                             "since it was recorded, or this machine rounds differently")
            actions, notes = _resimulate(env, src, obs, shots, check, progress)
            mode = "stored actions" if src.trace.actions is not None else "policy"
        if len(actions) != src.trace.num_steps:
            raise ReplayMismatch(f"{name}: the replay ran {len(actions)} steps, the trace "
                                 f"holds {src.trace.num_steps}")
        replay = _assemble(src, cfg, env, shots, actions, mode, check.worst)
        replay.agreement, replay.notes = shots.agreement, notes
        replay.warnings = [] if restoring else check.note()
    finally:
        if shots is not None:
            shots.close()
        env.close()
        release_gl()
    replay.timings["render_s"] = shots.render_s
    replay.timings["policy_s"] = shots.policy_s
    replay.timings["simulate_s"] = time.perf_counter() - t0 - shots.render_s - shots.policy_s
    return replay


def with_states(src: ReplaySource, closed_loop: bool = False) -> tuple[Any, float, bool, bool]:
    """The episode recorded again with the physics state of every step, for a trace saved
    before version 3: its stored actions (or, with `closed_loop`, its policy) driven through
    the evaluation's own `rollout` from reset(seed). Returns (new trace, its largest deviation
    from the old trace's positions in m, success, partial); the caller decides whether the
    outcome is the stored one."""
    tr, name = src.trace, f"episode {src.episode_id if src.episode_id is not None else src.uid}"
    if tr.actions is None and not closed_loop:
        raise NotReplayable(f"{name}: its trace (version 1) stores no actions to drive")
    agent = policy_agent(src) if closed_loop else StoredActions(tr.actions)
    env = rollout_env(src.task, src.perturbation, seed=src.seed)
    try:
        result = rollout(env, agent, src.seed)
    finally:
        env.close()
        release_gl()
    new = result.trace
    if new.num_steps != tr.num_steps:
        raise ReplayMismatch(f"{name}: driven again it ran {new.num_steps} steps, the trace "
                             f"holds {tr.num_steps}")
    gaps = [np.abs(new.ee_pos - tr.ee_pos).max()]
    gaps += [np.abs(new.object_pos[k] - v).max() for k, v in tr.object_pos.items()
             if k in new.object_pos]
    new.meta = {**tr.meta, **new.meta}
    return new, float(max(gaps)), result.success, result.partial


def _assemble(src: ReplaySource, cfg: ReplayConfig, env: Any, shots: _Shots,
              actions: np.ndarray, mode: str, worst: float) -> Replay:
    frames = {c: np.stack(v) for c, v in shots.frames.items()}
    segs = {c: np.stack(v) if cfg.segmentation else None for c, v in shots.segs.items()}
    return Replay(src.uid, cfg.size, frames, segs, shots.views, np.asarray(actions, float),
                  np.array(shots.ee), np.array(shots.opening), _tracks(env, shots),
                  float(env.cfg.control_hz), mode, worst,
                  observations=np.stack(shots.observations), states=np.stack(shots.states))


# ----------------------------------------------------------------------------- frames
def compose(replay: Replay, camera: str, overlays: Overlays | None = None,
            onset_frame: int | None = None) -> np.ndarray:
    """The replay's frames (T+1, S, S, 3) of one camera with the chosen overlays drawn."""
    if camera not in replay.frames:
        raise ReplayError(f"camera {camera!r} was not rendered; rendered: "
                          f"{', '.join(replay.frames)}")
    overlays = overlays or Overlays()
    frames = replay.frames[camera]
    if not overlays.any:
        return frames
    if overlays.outline and replay.segs[camera] is None:
        raise ReplayError("the target outline needs a replay rendered with segmentation")
    n, segs = len(frames), replay.segs[camera]
    return np.stack([
        draw(frames[t], FrameFacts(t, n, replay.views[camera][t], replay.ee_pos[t],
                                   replay.actions[t] if t < len(replay.actions) else None,
                                   None if segs is None else segs[t], onset_frame), overlays)
        for t in range(n)])
