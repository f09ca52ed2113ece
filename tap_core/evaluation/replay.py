"""Replays of stored evaluation episodes, rendered on demand at a chosen size from the policy
camera and a close-up camera.

A trace holds the physics state of every step (`Trace.states`, since version 3), so a replay
restores each state and renders it: no physics step and no policy call decide what is shown, and
the replay is the recorded episode on any machine and with any renderer (MuJoCo leaves a
rollout's body positions at the last substep's start after mj_step, so its frames lag the
stored state by one substep of motion, a few 1e-4 m; a restored frame shows the state itself).
The policy's agreement
with the stored actions is measured on the restored frames as information ("acts within 4e-4 of
the stored actions"), never as a reason to refuse; a replay is refused only when the stored
states do not fit the scene (other bodies, other sizes). Older traces fall back to driving their
stored actions (version 2) or the policy (version 1) through the simulator, checked against the
trace in millimetres: a warning from 1 mm, a refusal from 1 cm.

MP4s are cached in `<workspace>/replays/<uid>-<camera>-<size>-<overlays>.mp4`, so a second
open is instant. Imported real-robot videos (source "import") have no simulator and are never
replayed: they keep their native resolution.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tap_core.errors import AnalysisError, TapError
from tap_core.evaluation.protocol import EXPERT
from tap_core.evaluation.rollout import cached_agent
from tap_core.policies.spec import PolicyRef
from tap_core.sim.overlays import FrameFacts, Overlays, draw
from tap_core.sim.views import CAMERAS, CLOSEUP, POLICY_CAMERA, CloseupCamera, View

DEFAULT_SIZE = 384
MIN_SIZE, MAX_SIZE = 128, 768
WARN_M, REFUSE_M = 1e-3, 1e-2  # replays without states: drift from the trace that warns / refuses
Progress = Callable[[int, int], None]


class ReplayError(AnalysisError):
    """A stored episode cannot be shown as a replay (the stored video is the fallback)."""


class NotReplayable(ReplayError):
    """The episode has no simulator behind it (imported video) or lacks what a replay needs
    (trace, checkpoint, perturbation)."""


class ReplayMismatch(ReplayError):
    """The replay departed from the stored trace: the checkpoint or the physics changed."""


def check_size(size: int) -> int:
    """The replay size, validated: an even number of pixels in [128, 768]."""
    try:
        value = int(size)
    except (TypeError, ValueError) as err:
        raise ReplayError(f"replay size {size!r} is not a number of pixels: give an even number in "
                          f"[{MIN_SIZE}, {MAX_SIZE}]") from err
    if value != size or not MIN_SIZE <= value <= MAX_SIZE or value % 2:
        raise ReplayError(f"replay size {size!r} must be an even number of pixels in "
                          f"[{MIN_SIZE}, {MAX_SIZE}] (default {DEFAULT_SIZE})")
    return value


@dataclass
class ReplayConfig:
    """How one replay is rendered and checked."""

    size: int = DEFAULT_SIZE  # square frames, pixels (even, 128-768)
    cameras: tuple[str, ...] = CAMERAS  # the policy camera and/or the close-up
    segmentation: bool = True  # also render segmentation (the target-outline overlay)
    agreement: bool = True  # also run the policy on the restored frames against the stored actions

    def __post_init__(self) -> None:
        self.size = check_size(self.size)
        self.cameras = tuple(self.cameras)
        bad = [c for c in self.cameras if c not in CAMERAS]
        if bad or not self.cameras:
            raise ReplayError(f"unknown cameras {bad}; choose from {', '.join(CAMERAS)}")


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


# ----------------------------------------------------------------------------- sources
@dataclass
class ReplaySource:
    """Everything a replay needs, resolved from a results-store row."""

    uid: str
    episode_id: int | None
    task: str
    seed: int
    perturbation: Any  # tap_core.sim.Perturbation
    checkpoint: str | None  # resolved path or spec, "expert", or None when it is missing
    trace: Any  # tap_core.data.trace.Trace
    missing: str = ""  # why the checkpoint is None
    trace_path: Path | None = None  # where the trace was read from


def stored_file(rel: str | None, roots: Sequence[Path]) -> Path | None:
    """The first of `roots` / rel that is a file and lies inside that root once resolved: a
    path from a store or a label file never leaves it."""
    if not rel:
        return None
    path = Path(rel)
    for root in roots:
        top = Path(root).resolve()
        found = (path if path.is_absolute() else top / path).resolve()
        if found.is_relative_to(top) and found.is_file():
            return found
    return None


def resolve_policy(ckpt: str, roots: Sequence[Path], name: str) -> str:
    """The stored policy of an episode with its path found inside one of `roots` (a native
    checkpoint or a `KIND:PATH` spec; a `callable:` spec names a module, kept as it is).
    Raises NotReplayable when it is missing or its path leaves the roots."""
    try:
        return str(PolicyRef.parse(ckpt).resolve(roots))
    except TapError as err:
        raise NotReplayable(f"{name}: its checkpoint {ckpt or '(none)'} is missing from "
                            f"{', '.join(map(str, roots))}") from err


def replay_source(episode: dict[str, Any], roots: Sequence[Path]) -> ReplaySource:
    """The replay inputs of a stored episode; `roots` are the folders its relative paths are
    resolved against (the store's folder, then the workspace). Raises NotReplayable."""
    from tap_core.data.trace import load_trace
    from tap_core.sim import Perturbation

    name = f"episode {episode.get('id', '?')} ({episode.get('uid', '?')})"
    if episode.get("source", "sim") != "sim":
        raise NotReplayable(f"{name} is an imported {episode.get('source')} video with no "
                            "simulator behind it; it is shown at its native resolution")
    pert = (episode.get("extras") or {}).get("perturbation")
    if pert is None or episode.get("seed") is None or not episode.get("task"):
        raise NotReplayable(f"{name} stores no task / seed / perturbation (extras."
                            "perturbation); only evaluation episodes can be replayed")
    trace_path = stored_file(episode.get("trace"), roots)
    if trace_path is None:
        raise NotReplayable(f"{name}: its trace {episode.get('trace') or '(none)'} is missing "
                            f"from {', '.join(map(str, roots))}")
    try:
        trace, perturbation = load_trace(trace_path), Perturbation(**pert)
    except (TapError, TypeError, ValueError) as err:
        raise NotReplayable(f"{name}: {err}") from err
    try:
        ckpt, missing = resolve_policy(episode.get("checkpoint") or "", roots, name), ""
    except NotReplayable as err:
        if trace.states is None:  # without states only the policy or its actions can replay
            raise
        ckpt, missing = None, str(err)
    return ReplaySource(str(episode.get("uid") or ""), episode.get("id"), episode["task"],
                        int(episode["seed"]), perturbation, ckpt, trace, missing, trace_path)


# ----------------------------------------------------------------------------- agents
def _agent(src: ReplaySource) -> Any:
    """The episode's policy as an agent; ReplayError says why there is none."""
    if src.checkpoint is None:
        raise NotReplayable(src.missing)
    try:
        PolicyRef.parse(src.checkpoint).check_trusted()
        return cached_agent(src.checkpoint)
    except TapError as err:
        raise NotReplayable(f"its policy does not load: {err}") from err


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


class _Agreement:
    """The policy acting on each restored frame beside the stored action: the largest gap."""

    def __init__(self, src: ReplaySource, env: Any) -> None:
        self.actions, self.worst, self.seconds, self.agent = src.trace.actions, 0.0, 0.0, None
        if src.checkpoint == EXPERT:
            self.why = "a scripted expert acted: there is no policy to compare"
        elif self.actions is None:
            self.why = "the trace stores no actions"
        else:
            try:
                self.agent, self.why = _agent(src), ""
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
            return None, f"agreement with the stored actions not measured: {self.why}"
        return self.worst, (f"the policy today acts within {self.worst:.1g} of the stored "
                            "actions on these frames")


# ----------------------------------------------------------------------------- simulate
class _Checker:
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


def _check_fits(env: Any, trace: Any, name: str) -> None:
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


class _Shots:
    """Renders the replay cameras at each step and keeps the world state for 3D."""

    def __init__(self, env: Any, cfg: ReplayConfig, target: str | None) -> None:
        from tap_core.sim.render import FrameRenderer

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
    import mujoco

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
    import mujoco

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
             check: _Checker, progress: Progress | None) -> tuple[np.ndarray, list[str]]:
    """Restore and render every stored state; the policy's agreement measured beside it."""
    states, total = src.trace.states, src.trace.num_steps
    agreement = _Agreement(src, env) if cfg.agreement else None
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


def _resimulate(env: Any, src: ReplaySource, obs: Any, shots: _Shots, check: _Checker,
                progress: Progress | None) -> tuple[np.ndarray, list[str]]:
    """A trace without states: drive its stored actions (or its policy) through the physics."""
    tr = src.trace
    agent = StoredActions(tr.actions) if tr.actions is not None else _agent(src)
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
    from tap_core.sim import make_env
    from tap_core.sim.render import release_gl

    cfg = cfg or ReplayConfig()
    name = f"episode {src.episode_id if src.episode_id is not None else src.uid}"
    restoring = src.trace.states is not None
    t0 = time.perf_counter()
    env = make_env(src.task, src.perturbation, seed=src.seed)
    target = next((n for n, r in env.roles.items() if r == "target"), None)
    shots = None
    try:
        if restoring:
            _check_fits(env, src.trace, name)
        obs = env.reset(seed=src.seed)
        shots = _Shots(env, cfg, target)
        if restoring:  # measured, never refused: the scene signature decides what fits
            check = _Checker(env, src.trace, name, float("inf"), "")
            actions, notes = _restore(env, src, cfg, obs, shots, check, progress)
            mode = "restored states"
        else:
            check = _Checker(env, src.trace, name, REFUSE_M, "the physics or the policy changed "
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
    from tap_core.evaluation.rollout import rollout
    from tap_core.sim import make_env
    from tap_core.sim.render import release_gl

    tr, name = src.trace, f"episode {src.episode_id if src.episode_id is not None else src.uid}"
    if tr.actions is None and not closed_loop:
        raise NotReplayable(f"{name}: its trace (version 1) stores no actions to drive")
    agent = _agent(src) if closed_loop else StoredActions(tr.actions)
    env = make_env(src.task, src.perturbation, seed=src.seed)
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


# ----------------------------------------------------------------------------- cache
_RECENT: OrderedDict[tuple[str, int, bool], Replay] = OrderedDict()
_LOCK = threading.Lock()  # one replay at a time: two cores, and EGL contexts per thread
KEEP_RECENT = 2


def replays_dir() -> Path:
    """Where replay MP4s and recordings are cached: <workspace>/replays."""
    from tap_core.workspace import workspace_dir

    return workspace_dir() / "replays"


def _stem(uid: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", uid)
    if not safe:
        raise ReplayError("the episode has no uid to name its cached replay by")
    return safe


def video_paths(episode: dict[str, Any], size: int, overlays: Overlays,
                onset_frame: int | None = None, cameras: Sequence[str] = CAMERAS,
                cache_dir: Path | None = None) -> dict[str, Path]:
    """The cached MP4 of each camera: <cache>/<uid>-<camera>-<size>-<overlays>.mp4."""
    folder, stem = Path(cache_dir or replays_dir()), _stem(str(episode.get("uid") or ""))
    tag = overlays.tag(onset_frame)
    return {c: folder / f"{stem}-{c}-{check_size(size)}-{tag}.mp4" for c in cameras}


def replay_episode(episode: dict[str, Any], roots: Sequence[Path], size: int = DEFAULT_SIZE,
                   *, segmentation: bool = True, progress: Progress | None = None) -> Replay:
    """The replay of a stored episode (kept in memory for the last few episodes, so toggling
    an overlay does not simulate again). Raises NotReplayable or ReplayMismatch."""
    size = check_size(size)
    key = (str(episode.get("uid")), size, segmentation)
    with _LOCK:
        for k in (key, (key[0], size, True)):
            if k in _RECENT:
                _RECENT.move_to_end(k)
                return _RECENT[k]
        src = replay_source(episode, roots)
        replay = simulate(src, ReplayConfig(size=size, segmentation=segmentation), progress)
        _RECENT[key] = replay
        while len(_RECENT) > KEEP_RECENT:
            _RECENT.popitem(last=False)
    return replay


def _encode(path: Path, frames: np.ndarray, fps: float) -> Path:
    """H.264 MP4 with x264's "veryfast" preset: a labeller waits for it, and at 384 px the
    default preset is about six times slower."""
    from tap_core.video import write_mp4

    return write_mp4(path, frames, fps=fps, preset="veryfast")


def _notes_path(episode: dict[str, Any], size: int, cache_dir: Path | None) -> Path:
    folder = Path(cache_dir or replays_dir())
    folder.mkdir(parents=True, exist_ok=True)
    return folder / f"{_stem(str(episode.get('uid') or ''))}-{check_size(size)}-notes.json"


def replay_notes(episode: dict[str, Any], size: int = DEFAULT_SIZE,
                 cache_dir: Path | None = None) -> tuple[list[str], list[str]]:
    """What the last replay of the episode at `size` told, for the page to show beside the
    videos: notes (how it was made, the policy's agreement with the stored actions) and
    warnings (drift from the trace). Empty when it was not replayed here."""
    path = _notes_path(episode, size, cache_dir)
    try:
        saved = json.loads(path.read_text())
        return ([f"Replay from {saved['mode']}.", *map(str, saved["notes"])],
                list(map(str, saved["warnings"])))
    except (OSError, ValueError, KeyError, TypeError):
        return [], []


def replay_videos(episode: dict[str, Any], roots: Sequence[Path], size: int = DEFAULT_SIZE,
                  overlays: Overlays | None = None, onset_frame: int | None = None, *,
                  cameras: Sequence[str] = CAMERAS, cache_dir: Path | None = None,
                  progress: Progress | None = None) -> dict[str, Path]:
    """H.264 MP4s of the replay, one per camera, from the cache or rendered now (the cameras
    are encoded in parallel: each is an ffmpeg process)."""
    overlays = overlays or Overlays()
    paths = video_paths(episode, size, overlays, onset_frame, cameras, cache_dir)
    if all(p.is_file() for p in paths.values()):
        return paths
    replay = replay_episode(episode, roots, size, segmentation=overlays.outline,
                            progress=progress)
    _notes_path(episode, size, cache_dir).write_text(json.dumps(
        {"mode": replay.mode, "agreement": replay.agreement, "notes": replay.notes,
         "warnings": replay.warnings}))
    todo = {cam: path for cam, path in paths.items() if not path.is_file()}
    with ThreadPoolExecutor(max_workers=2) as pool:
        jobs = [pool.submit(_encode, path, compose(replay, cam, overlays, onset_frame),
                            replay.control_hz) for cam, path in todo.items()]
        for job in jobs:
            job.result()
    return paths


# ----------------------------------------------------------------------------- background
@dataclass
class Render:
    """One `replay_videos` call running in a background thread, so that a page's script runs
    stay short while it renders (a key pressed meanwhile reaches its callback). `done` and
    `total` follow the replay's steps; `future.result()` gives the video paths or raises."""

    future: Future
    done: int = 0
    total: int = 0

    def progress(self, done: int, total: int) -> None:
        self.done, self.total = done, total


_RENDERS: OrderedDict[tuple[str, ...], Render] = OrderedDict()
_RENDERS_LOCK = threading.Lock()
_RENDER_POOL: list[ThreadPoolExecutor] = []  # one thread, made on first use
KEEP_RENDERS = 64  # finished renders remembered (their result or error is shown again)


def render_in_background(episode: dict[str, Any], roots: Sequence[Path],
                         size: int = DEFAULT_SIZE, overlays: Overlays | None = None,
                         onset_frame: int | None = None, *,
                         cache_dir: Path | None = None) -> Render:
    """The background render of an episode's replay videos: the one already running or
    finished for the same videos, else a new one (also when the cached files went away)."""
    overlays = overlays or Overlays()
    cache_dir = Path(cache_dir or replays_dir())  # the caller's workspace, not the worker's
    paths = video_paths(episode, size, overlays, onset_frame, cache_dir=cache_dir)
    key = tuple(str(p) for p in paths.values())
    with _RENDERS_LOCK:
        job = _RENDERS.get(key)
        stale = (job is not None and job.future.done() and job.future.exception() is None
                 and not all(p.is_file() for p in paths.values()))
        if job is None or stale:
            if not _RENDER_POOL:
                _RENDER_POOL.append(ThreadPoolExecutor(1, thread_name_prefix="replay"))
            job = Render(Future())
            job.future = _RENDER_POOL[0].submit(
                replay_videos, episode, list(roots), size, overlays, onset_frame,
                cache_dir=cache_dir, progress=job.progress)
            _RENDERS[key] = job
        _RENDERS.move_to_end(key)
        while len(_RENDERS) > KEEP_RENDERS and next(iter(_RENDERS.values())).future.done():
            _RENDERS.popitem(last=False)
    return job


# ----------------------------------------------------------------------------- 3D replay
GRIPPER_COLOURS = {"open": (40, 170, 80), "closed": (210, 50, 50)}
ROLE_COLOURS = {"target": (255, 140, 0), "other": (120, 160, 220), "distractor": (180, 80, 200)}


def _slugs(names: Sequence[str]) -> list[str]:
    out: list[str] = []
    for name in names:
        base = re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_") or "run"
        slug, k = base, 2
        while slug in out:
            slug, k = f"{base}_{k}", k + 1
        out.append(slug)
    return out


def recording_bytes(replays: Sequence[tuple[str, Replay]], jpeg_quality: int = 85) -> bytes:
    """A Rerun .rrd of one or more replays on one `step` timeline, one entity tree per run:
    object poses as boxes, the end-effector path coloured by gripper state, the camera frames
    (with their pinhole poses, so they show in 3D). Open with `rerun file.rrd`."""
    import rerun as rr

    if not replays:
        raise ReplayError("give at least one replay to record")
    rec = rr.RecordingStream("tap_replay")
    stream = rec.memory_recording()
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for slug, (name, replay) in zip(_slugs([n for n, _ in replays]), replays, strict=True):
        _log_run(rec, slug, name, replay, jpeg_quality)
    rec.flush()
    return stream.drain_as_bytes()


def _ee_strips(replay: Replay) -> tuple[list[np.ndarray], list[tuple[int, int, int]]]:
    """Two-point segments of the EE path, each coloured by the gripper command taken there."""
    strips, colours = [], []
    for t in range(len(replay.actions)):
        state = "open" if replay.actions[t, 6] >= 0.5 else "closed"
        strips.append(replay.ee_pos[t:t + 2])
        colours.append(GRIPPER_COLOURS[state])
    return strips, colours


def _log_run(rec: Any, slug: str, name: str, replay: Replay, jpeg_quality: int) -> None:
    import rerun as rr

    root = f"world/{slug}"
    strips, colours = _ee_strips(replay)
    rec.log(f"{root}/ee_path", rr.LineStrips3D(strips, colors=colours, radii=0.002), static=True)
    rec.log(f"{root}/label", rr.TextLog(f"{name}: {replay.mode} replay, {replay.num_frames} "
                                        f"frames, max deviation {1e3 * replay.max_deviation:.3g}"
                                        " mm"), static=True)
    names = list(replay.objects)
    for t in range(replay.num_frames):
        rec.set_time("step", sequence=t)
        rec.set_time("time", duration=t / replay.control_hz)
        tracks = [replay.objects[n] for n in names]
        rec.log(f"{root}/objects", rr.Boxes3D(
            centers=[o.pos[t] for o in tracks], half_sizes=[o.half_size for o in tracks],
            quaternions=[rr.Quaternion(xyzw=np.r_[o.quat[t][1:], o.quat[t][0]]) for o in tracks],
            colors=[ROLE_COLOURS.get(o.role, (200, 200, 200)) for o in tracks], labels=names))
        opening = "open" if t >= len(replay.actions) or replay.actions[t, 6] >= 0.5 else "closed"
        rec.log(f"{root}/ee", rr.Points3D([replay.ee_pos[t]], radii=0.008,
                                          colors=[GRIPPER_COLOURS[opening]]))
        for cam, frames in replay.frames.items():
            view = replay.views[cam][t]
            rec.log(f"{root}/{cam}", rr.Transform3D(translation=view.pos,
                                                    mat3x3=view.rotation()))
            rec.log(f"{root}/{cam}", rr.Pinhole(focal_length=float(view.focal), width=view.size,
                                                height=view.size, image_plane_distance=0.1))
            rec.log(f"{root}/{cam}/image", rr.Image(frames[t]).compress(jpeg_quality))


def recording_file(named: Sequence[tuple[str, dict[str, Any]]], roots: Sequence[Path],
                   size: int = DEFAULT_SIZE, cache_dir: Path | None = None,
                   progress: Progress | None = None) -> Path:
    """The cached .rrd of one or more stored episodes (named runs of a side-by-side run)."""
    folder = Path(cache_dir or replays_dir())
    stem = "+".join(_stem(str(ep.get("uid") or "")) for _, ep in named)
    path = folder / f"{stem}-{check_size(size)}.rrd"
    if path.is_file():
        return path
    replays = [(n, replay_episode(ep, roots, size, segmentation=False, progress=progress))
               for n, ep in named]
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(recording_bytes(replays))
    tmp.replace(path)
    return path


def episode_roots(store: Any) -> list[Path]:
    """Folders a store's relative media paths resolve against (its folder, the workspace)."""
    from tap_core.failures.queue import media_roots

    return media_roots(store)


__all__ = [
    "CAMERAS", "CLOSEUP", "DEFAULT_SIZE", "MAX_SIZE", "MIN_SIZE", "POLICY_CAMERA",
    "NotReplayable", "Overlays", "Replay", "ReplayConfig", "ReplayError", "ReplayMismatch",
    "check_size", "compose", "episode_roots", "recording_bytes",
    "recording_file", "replay_episode", "replay_notes", "replay_source", "replay_videos",
    "simulate",
    "video_paths", "with_states",
]
