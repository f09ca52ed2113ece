"""Rerun recordings of replays: one or more runs on one `step` timeline, object poses as boxes,
the end-effector path coloured by gripper state, the camera frames with their pinhole poses.
Open a .rrd with `rerun file.rrd`."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tap_core.evaluation.replay.cache import replay_episode, replays_dir, uid_stem
from tap_core.evaluation.replay.config import DEFAULT_SIZE, Progress, ReplayError, check_size
from tap_core.evaluation.replay.simulation import Replay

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
    import rerun as rr  # heavy: rerun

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
    import rerun as rr  # heavy: rerun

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
    stem = "+".join(uid_stem(str(ep.get("uid") or "")) for _, ep in named)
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
