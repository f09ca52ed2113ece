"""Replay videos rendered in a background thread, so that a page's script runs stay short while
one renders (a key pressed meanwhile reaches its callback)."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tap_core.evaluation.replay.cache import replay_videos, replays_dir, video_paths
from tap_core.evaluation.replay.config import DEFAULT_SIZE
from tap_core.sim.overlays import Overlays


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
