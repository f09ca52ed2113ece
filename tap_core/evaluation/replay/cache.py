"""The replay MP4 cache: `<workspace>/replays/<uid>-<camera>-<size>-<overlays>.mp4`, so a second
open is instant, with the last few replays kept in memory (toggling an overlay does not
simulate again) and what each replay told (its notes) beside the videos."""

from __future__ import annotations

import json
import re
import threading
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from tap_core.evaluation.replay.config import (
    DEFAULT_SIZE,
    Progress,
    ReplayConfig,
    ReplayError,
    check_size,
)
from tap_core.evaluation.replay.simulation import Replay, compose, simulate
from tap_core.evaluation.replay.source import replay_source
from tap_core.sim.overlays import Overlays
from tap_core.sim.views import CAMERAS
from tap_core.video import write_mp4
from tap_core.workspace import workspace_dir

RECENT: OrderedDict[tuple[str, int, bool], Replay] = OrderedDict()  # the last replays, newest last
_LOCK = threading.Lock()  # one replay at a time: two cores, and EGL contexts per thread
KEEP_RECENT = 2


def replays_dir() -> Path:
    """Where replay MP4s and recordings are cached: <workspace>/replays."""
    return workspace_dir() / "replays"


def uid_stem(uid: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", uid)
    if not safe:
        raise ReplayError("the episode has no uid to name its cached replay by")
    return safe


def video_paths(episode: dict[str, Any], size: int, overlays: Overlays,
                onset_frame: int | None = None, cameras: Sequence[str] = CAMERAS,
                cache_dir: Path | None = None) -> dict[str, Path]:
    """The cached MP4 of each camera: <cache>/<uid>-<camera>-<size>-<overlays>.mp4."""
    folder, stem = Path(cache_dir or replays_dir()), uid_stem(str(episode.get("uid") or ""))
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
            if k in RECENT:
                RECENT.move_to_end(k)
                return RECENT[k]
        src = replay_source(episode, roots)
        replay = simulate(src, ReplayConfig(size=size, segmentation=segmentation), progress)
        RECENT[key] = replay
        while len(RECENT) > KEEP_RECENT:
            RECENT.popitem(last=False)
    return replay


def _encode(path: Path, frames: np.ndarray, fps: float) -> Path:
    """H.264 MP4 with x264's "veryfast" preset: a labeller waits for it, and at 384 px the
    default preset is about six times slower."""
    return write_mp4(path, frames, fps=fps, preset="veryfast")


def _notes_path(episode: dict[str, Any], size: int, cache_dir: Path | None) -> Path:
    folder = Path(cache_dir or replays_dir())
    folder.mkdir(parents=True, exist_ok=True)
    return folder / f"{uid_stem(str(episode.get('uid') or ''))}-{check_size(size)}-notes.json"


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
