"""Replays of stored evaluation episodes: simulated again, rendered on demand at a chosen size
from the policy camera and a close-up camera, checked step by step against the stored trace.

Evaluation is deterministic (checkpoint, task, perturbation and seed fix an episode), so a
results-store row is enough to run it again; the stored 128 px video stays the fallback. A
replay drives the same `record_episode` loop as the evaluation: the policy still acts on the
env's own 128 px observation, and the extra cameras are rendered by a second renderer after
each step, so they change neither what the policy sees nor the physics. Every step is compared
with the trace (end-effector and object positions); a difference beyond the tolerance raises
`ReplayMismatch` (a changed or different checkpoint, changed physics, another machine's
floating-point rounding). Where the trace also holds the actions (`Trace.actions`, every trace
since version 2), the stored actions drive the replay and the policy must reproduce each of
them, which makes the replay immune to rounding differences of the network.

MP4s are cached in `<workspace>/replays/<uid>-<camera>-<size>-<overlays>.mp4`, so a second
open is instant. Imported real-robot videos (source "import") have no simulator and are never
replayed: they keep their native resolution.
"""

from __future__ import annotations

import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tap_core.data.record import record_episode
from tap_core.errors import AnalysisError, TapError
from tap_core.evaluation.protocol import EXPERT, is_policy_spec
from tap_core.evaluation.rollout import cached_agent
from tap_core.sim.overlays import FrameFacts, Overlays, draw
from tap_core.sim.views import CAMERAS, CLOSEUP, POLICY_CAMERA, CloseupCamera, View

DEFAULT_SIZE = 384
MIN_SIZE, MAX_SIZE = 128, 768
TOLERANCE_M = 1e-4  # trace check: end-effector and object positions, metres
ACTION_TOLERANCE = 1e-4  # stored-action check: env units (m, rad, gripper)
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
    tolerance: float = TOLERANCE_M  # largest allowed EE / object deviation, metres
    action_tolerance: float = ACTION_TOLERANCE  # largest policy-vs-stored action difference

    def __post_init__(self) -> None:
        self.size = check_size(self.size)
        self.cameras = tuple(self.cameras)
        bad = [c for c in self.cameras if c not in CAMERAS]
        if bad or not self.cameras:
            raise ReplayError(f"unknown cameras {bad}; choose from {', '.join(CAMERAS)}")
        if not (self.tolerance > 0 and self.action_tolerance > 0):
            raise ReplayError("replay tolerances must be positive")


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
    mode: str  # "policy" (closed loop) or "stored actions" (checked against the policy)
    max_deviation: float  # largest EE / object deviation from the trace, m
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
    checkpoint: str  # resolved path, or "expert"
    trace: Any  # tap_core.data.trace.Trace


def _resolve(rel: str | None, roots: Sequence[Path], any_kind: bool = False) -> Path | None:
    """The first of `roots` / rel that is a file (or, with any_kind, a folder too)."""
    if not rel:
        return None
    path = Path(rel)
    candidates = [path] if path.is_absolute() else [Path(r) / path for r in roots]
    return next((p for p in candidates if p.is_file() or (any_kind and p.is_dir())), None)


def resolve_policy(ckpt: str, roots: Sequence[Path], name: str) -> str:
    """The stored policy of an episode, with its path found under `roots`: a native
    checkpoint, a `KIND:PATH` spec (its PATH resolved, options kept) or a `callable:` spec
    (module names are imported, not resolved). Raises NotReplayable when it is missing."""
    if ckpt == EXPERT:
        return ckpt
    if is_policy_spec(ckpt):
        kind, _, rest = ckpt.partition(":")
        if kind == "callable":
            return ckpt
        path, sep, query = rest.partition("?")
        tries = [path] if kind != "tap" else [path, str(Path(path).with_suffix(".safetensors"))]
        found = next((f for f in (_resolve(t, roots, any_kind=True) for t in tries) if f), None)
        spec = f"{kind}:{found}{sep}{query}" if found else None
    else:
        found = _resolve(str(Path(ckpt).with_suffix(".safetensors")), roots) if ckpt else None
        spec = str(found) if found else None
    if spec is None:
        raise NotReplayable(f"{name}: its checkpoint {ckpt or '(none)'} is missing from "
                            f"{', '.join(map(str, roots))}")
    return spec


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
    ckpt = resolve_policy(episode.get("checkpoint") or "", roots, name)
    trace_path = _resolve(episode.get("trace"), roots)
    if trace_path is None:
        raise NotReplayable(f"{name}: its trace {episode.get('trace') or '(none)'} is missing, "
                            "so a replay could not be checked")
    try:
        trace, perturbation = load_trace(trace_path), Perturbation(**pert)
    except (TapError, TypeError) as err:
        raise NotReplayable(f"{name}: {err}") from err
    return ReplaySource(str(episode.get("uid") or ""), episode.get("id"), episode["task"],
                        int(episode["seed"]), perturbation, ckpt, trace)


# ----------------------------------------------------------------------------- agents




class CheckedActions:
    """Drives the stored actions; the policy still acts on every frame and must agree with
    each stored action (a changed checkpoint is caught at its first different action)."""

    def __init__(self, inner: Any, actions: np.ndarray, tolerance: float, name: str) -> None:
        self.inner, self.actions, self.tolerance, self.name = inner, actions, tolerance, name
        self.t = 0

    def reset(self, env: Any) -> None:
        self.inner.reset(env)
        self.t = 0

    def act(self, obs: Any) -> np.ndarray:
        if self.t >= len(self.actions):
            raise ReplayMismatch(f"{self.name}: the replay runs past the {len(self.actions)} "
                                 "stored actions")
        own, stored = np.asarray(self.inner.act(obs), float), self.actions[self.t]
        gap = float(np.abs(own - stored).max())
        if gap > self.tolerance:
            raise ReplayMismatch(f"{self.name}: at step {self.t} the policy acts {own.round(4)}"
                                 f" but the stored action is {stored.round(4)} (differs by "
                                 f"{gap:.2g} > {self.tolerance:g}): the checkpoint changed")
        self.t += 1
        return stored.copy()


# ----------------------------------------------------------------------------- simulate
class _Checker:
    """Compares the env with the trace at each step; raises ReplayMismatch."""

    def __init__(self, env: Any, trace: Any, tolerance: float, name: str) -> None:
        self.env, self.trace, self.tolerance, self.name = env, trace, tolerance, name
        self.worst = 0.0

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
        self.worst = max(self.worst, float(gap))
        if gap > self.tolerance:
            raise ReplayMismatch(
                f"{self.name}: at step {t} the {what} is {1e3 * gap:.3g} mm from the stored "
                f"trace (tolerance {1e3 * self.tolerance:g} mm): the checkpoint or the physics "
                "changed since it was recorded")


class _Shots:
    """Renders the replay cameras after each step and keeps the world state for 3D."""

    def __init__(self, env: Any, cfg: ReplayConfig, target: str | None) -> None:
        from tap_core.sim.render import FrameRenderer

        self.env, self.cfg, self.target = env, cfg, target
        self.renderer = FrameRenderer(env.model, cfg.size, POLICY_CAMERA, cfg.segmentation)
        self.closeup = CloseupCamera()
        self.frames = {c: [] for c in cfg.cameras}
        self.segs = {c: [] for c in cfg.cameras}
        self.views = {c: [] for c in cfg.cameras}
        self.ee, self.opening, self.obj_pos, self.obj_quat = [], [], [], []
        self.render_s = 0.0

    def take(self) -> None:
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


def _acting_agent(src: ReplaySource, cfg: ReplayConfig, name: str) -> tuple[Any, str]:
    agent = cached_agent(src.checkpoint)
    if src.trace.actions is None:  # a version-1 trace: closed loop, checked step by step
        return agent, "policy"
    return CheckedActions(agent, src.trace.actions, cfg.action_tolerance, name), "stored actions"


def simulate(src: ReplaySource, cfg: ReplayConfig | None = None,
             progress: Progress | None = None) -> Replay:
    """Run the episode again, render its cameras and check it against the trace."""
    from tap_core.sim import make_env
    from tap_core.sim.render import release_gl

    cfg = cfg or ReplayConfig()
    name = f"episode {src.episode_id if src.episode_id is not None else src.uid}"
    t0 = time.perf_counter()
    env = make_env(src.task, src.perturbation, seed=src.seed)
    target = next((n for n, r in env.roles.items() if r == "target"), None)
    shots = None
    try:
        agent, mode = _acting_agent(src, cfg, name)
        obs = env.reset(seed=src.seed)
        agent.reset(env)
        check, shots = _Checker(env, src.trace, cfg.tolerance, name), _Shots(env, cfg, target)
        check(0)
        shots.take()
        total = src.trace.num_steps

        def on_step(t: int, action: np.ndarray, info: Any) -> None:
            check(t)
            shots.take()
            if progress is not None:
                progress(t, total)

        rec = record_episode(env, agent, obs, steps=env.max_steps,
                             until=lambda info: info.done, on_step=on_step)
        if len(rec.actions) != total:
            raise ReplayMismatch(f"{name}: the replay ran {len(rec.actions)} steps, the trace "
                                 f"holds {total}")
        replay = _assemble(src, cfg, env, shots, rec, mode, check.worst)
    finally:
        if shots is not None:
            shots.close()
        env.close()
        release_gl()
    replay.timings["simulate_s"] = time.perf_counter() - t0 - shots.render_s
    replay.timings["render_s"] = shots.render_s
    return replay


def _assemble(src: ReplaySource, cfg: ReplayConfig, env: Any, shots: _Shots, rec: Any,
              mode: str, worst: float) -> Replay:
    frames = {c: np.stack(v) for c, v in shots.frames.items()}
    segs = {c: np.stack(v) if cfg.segmentation else None for c, v in shots.segs.items()}
    return Replay(src.uid, cfg.size, frames, segs, shots.views, np.array(rec.actions, float),
                  np.array(shots.ee), np.array(shots.opening), _tracks(env, shots),
                  float(env.cfg.control_hz), mode, worst,
                  observations=np.stack(rec.frames), states=np.stack(rec.states))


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


def replay_videos(episode: dict[str, Any], roots: Sequence[Path], size: int = DEFAULT_SIZE,
                  overlays: Overlays | None = None, onset_frame: int | None = None, *,
                  cameras: Sequence[str] = CAMERAS, cache_dir: Path | None = None,
                  progress: Progress | None = None) -> dict[str, Path]:
    """H.264 MP4s of the replay, one per camera, from the cache or rendered now (the cameras
    are encoded in parallel: each is an ffmpeg process)."""
    from concurrent.futures import ThreadPoolExecutor

    overlays = overlays or Overlays()
    paths = video_paths(episode, size, overlays, onset_frame, cameras, cache_dir)
    if all(p.is_file() for p in paths.values()):
        return paths
    replay = replay_episode(episode, roots, size, segmentation=overlays.outline,
                            progress=progress)
    todo = {cam: path for cam, path in paths.items() if not path.is_file()}
    with ThreadPoolExecutor(max_workers=2) as pool:
        jobs = [pool.submit(_encode, path, compose(replay, cam, overlays, onset_frame),
                            replay.control_hz) for cam, path in todo.items()]
        for job in jobs:
            job.result()
    return paths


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


# ----------------------------------------------------------------------------- bench


def episode_roots(store: Any) -> list[Path]:
    """Folders a store's relative media paths resolve against (its folder, the workspace)."""
    from tap_core.failures.queue import media_roots

    return media_roots(store)


__all__ = [
    "CAMERAS", "CLOSEUP", "DEFAULT_SIZE", "MAX_SIZE", "MIN_SIZE", "POLICY_CAMERA",
    "NotReplayable", "Overlays", "Replay", "ReplayConfig", "ReplayError", "ReplayMismatch",
    "check_size", "compose", "episode_roots", "recording_bytes",
    "recording_file", "replay_episode", "replay_source", "replay_videos", "simulate",
    "video_paths",
]
