"""Workbench episodes written as a LeRobot v3.0 dataset (see the package docstring)."""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from tap_core.data.episode import Episode
from tap_core.data.lerobot import tables
from tap_core.data.lerobot.format import (
    DATA_PATH,
    DEFAULT_CAMERA_KEY,
    EPISODES_PATH,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_FILES_SIZE_IN_MB,
    VIDEO_PATH,
    export_features,
    export_info,
    write_json,
)
from tap_core.data.lerobot.video import VideoWriter, resolve_codec, video_info
from tap_core.errors import ConfigError, DataError

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
# the frame columns that get stats, in the order LeRobot lists them
STATS_COLUMNS = ("observation.state", "action", "timestamp", "frame_index", "episode_index",
                 "index", "task_index")


def export_lerobot(
    episodes: Iterable[Episode],
    out_dir: str | os.PathLike,
    *,
    fps: int | None = None,
    robot_type: str = "widowx_250",
    camera_key: str = DEFAULT_CAMERA_KEY,
    codec: str | None = "auto",
    gop: int = 2,
    last_frame: str = "pad",
    episode_columns: Mapping[int, Mapping[str, Any]] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write `episodes` as a LeRobot v3.0 dataset in `out_dir`; returns `out_dir`.

    fps: the dataset rate (an integer, as LeRobot requires); None = the episodes' control_hz,
    which must then agree. codec: "auto" (AV1 if available, else H.264), "libsvtav1",
    "libaom-av1", "h264" / "libx264". gop: keyframe interval (LeRobot's default 2 keeps random
    access cheap). last_frame: "pad" (keep the final observation with a hold action) or
    "drop" (see the package docstring). episode_columns: extra episode-level columns by the
    episode's position in `episodes` (e.g. {3: {"tap.failure_category": "semantic",
    "tap.failure_subtype": "wrong_object", "tap.suggestion": "..."}}); values must be
    JSON scalars or strings. Each episode also gets `tap.task`, `tap.source`, `tap.seed`,
    `tap.meta` (its meta as JSON) and, where its meta has one, `tap.success`.

    The dataset is built in a temporary folder next to `out_dir` and renamed into place, so a
    failure leaves no partial dataset. An existing `out_dir` is refused unless overwrite."""
    _check_options(last_frame, gop, camera_key)
    vcodec = resolve_codec(codec)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner at info level
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise DataError(f"{out} already exists and is not empty; refusing to overwrite it")
    plan = ExportPlan(fps, robot_type, camera_key, vcodec, gop, last_frame,
                      {int(k): dict(v) for k, v in (episode_columns or {}).items()})
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:6]}"
    tmp.mkdir()
    try:
        _write_dataset(episodes, tmp, plan)
        if out.exists():
            shutil.rmtree(out)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _check_options(last_frame: str, gop: int, camera_key: str) -> None:
    if last_frame not in ("pad", "drop"):
        raise ConfigError(f"last_frame={last_frame!r} must be 'pad' or 'drop'")
    if not isinstance(gop, int) or gop < 1:
        raise ConfigError(f"gop={gop!r} must be an integer >= 1")
    if not camera_key or "/" in camera_key:
        raise ConfigError(f"camera_key={camera_key!r} must be a non-empty name without '/'")


class ExportPlan(NamedTuple):
    """The checked options of one export."""

    fps: float | None  # None: the first episode's control_hz
    robot_type: str
    camera_key: str
    codec: str  # the PyAV encoder
    gop: int
    last_frame: str  # "pad" or "drop"
    extra: dict[int, dict[str, Any]]  # episode_columns by episode position


def _write_dataset(episodes: Iterable[Episode], root: Path, plan: ExportPlan) -> None:
    dataset = _Dataset(root, plan)
    n = -1
    for n, ep in enumerate(episodes):
        dataset.add(n, ep)
    if n < 0:
        raise DataError("no episodes to export")
    unknown = sorted(set(plan.extra) - set(range(n + 1)))
    if unknown:
        raise ConfigError(f"episode_columns names episodes {unknown}, but only 0..{n} exist")
    dataset.video.close()
    dataset.write()


class _Dataset:
    """An export under way: the episodes added so far, written out by `write`."""

    def __init__(self, root: Path, plan: ExportPlan) -> None:
        self.root, self.plan = root, plan
        self.fps = plan.fps  # the dataset's fps, an integer once episode 0 is in
        self.shape: tuple[int, ...] | None = None  # frame shape (H, W, 3) of episode 0
        self.state_dim: int | None = None
        self.video: VideoWriter | None = None
        self.tasks: dict[str, int] = {}  # instruction -> task_index
        self.frame_columns: list[dict[str, np.ndarray]] = []  # per episode
        self.rows: list[dict[str, Any]] = []  # the episode index
        self.image_sample: list[np.ndarray] = []
        self.total = 0  # frames so far

    def add(self, n: int, ep: Episode) -> None:
        """Episode `n`: its frames to the video, its columns and its episode row."""
        self._check(n, ep)
        frames, states, actions, pad = _frames_and_actions(n, ep, self.plan.last_frame)
        task_index = self.tasks.setdefault(ep.instruction, len(self.tasks))
        columns = self._frame_columns(n, states, actions, pad, task_index)
        self.frame_columns.append(columns)
        vinfo = self.video.add_episode(frames)
        stats = {**_column_stats(columns), self.plan.camera_key: _image_stats(frames)}
        self.rows.append(self._episode_row(n, ep, len(actions), vinfo, stats))
        self.image_sample.append(frames[:: max(1, len(actions) // 10)])
        self.total += len(actions)

    def _check(self, n: int, ep: Episode) -> None:
        if not isinstance(ep, Episode):
            raise DataError(f"episode {n} is a {type(ep).__name__}, not an Episode")
        if self.fps is None:
            self.fps = ep.control_hz
        if abs(ep.control_hz - self.fps) > 1e-6:
            raise DataError(f"episode {n} runs at {ep.control_hz} Hz but the dataset at "
                            f"{self.fps} Hz (LeRobot datasets have one fps; resample first)")
        if n == 0:
            self._start(ep)
        if ep.frames.shape[1:] != self.shape:
            raise DataError(f"episode {n} has frames {ep.frames.shape[1:]}, episode 0 "
                            f"{self.shape}: one camera feature needs one frame size")
        if ep.states.shape[1] != self.state_dim:
            raise DataError(f"episode {n} has state dim {ep.states.shape[1]}, episode 0 "
                            f"{self.state_dim}")

    def _start(self, first: Episode) -> None:
        """The dataset's fps, frame shape, state dim and video, from episode 0."""
        fps = self.fps
        if abs(fps - round(fps)) > 1e-6 or round(fps) < 1:
            raise ConfigError(f"fps={fps} must be a positive integer for LeRobot")
        self.fps = int(round(fps))
        self.shape, self.state_dim = first.frames.shape[1:], first.states.shape[1]
        h, w = self.shape[:2]
        if h % 2 or w % 2:
            raise DataError(f"frames of {w}x{h} px: yuv420p needs even sides")
        self.video = VideoWriter(self.root, self.plan.camera_key, self.fps, (h, w),
                                 self.plan.codec, self.plan.gop, VIDEO_FILES_SIZE_IN_MB)

    def _frame_columns(self, n: int, states: np.ndarray, actions: np.ndarray, pad: np.ndarray,
                       task_index: int) -> dict[str, np.ndarray]:
        """The data file's columns of episode `n` (its frames follow those added so far)."""
        length = len(actions)
        fi = np.arange(length, dtype=np.int64)
        done = np.zeros(length, dtype=bool)
        done[-1] = True
        return {
            "observation.state": states,
            "action": actions,
            "next.done": done,
            "tap.action_is_pad": pad,
            "timestamp": (fi / self.fps).astype(np.float32),
            "frame_index": fi,
            "episode_index": np.full(length, n, dtype=np.int64),
            "index": np.arange(self.total, self.total + length, dtype=np.int64),
            "task_index": np.full(length, task_index, dtype=np.int64),
        }

    def _episode_row(self, n: int, ep: Episode, length: int, vinfo: dict[str, Any],
                     stats: dict[str, dict[str, Any]]) -> dict[str, Any]:
        row: dict[str, Any] = {
            "episode_index": n, "tasks": [ep.instruction], "length": length,
            "data/chunk_index": 0, "data/file_index": 0,
            "dataset_from_index": self.total, "dataset_to_index": self.total + length,
            **vinfo,
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            "tap.task": ep.task, "tap.source": ep.source, "tap.seed": int(ep.seed),
            "tap.meta": json.dumps(ep.meta, sort_keys=True, default=_json_default),
        }
        if "success" in ep.meta and ep.meta["success"] is not None:
            row["tap.success"] = bool(ep.meta["success"])
        for key, value in self.plan.extra.get(n, {}).items():
            if key in row and not key.startswith("tap."):
                raise ConfigError(f"episode column {key!r} would replace a LeRobot column")
            row[key] = value
        for feat, st in stats.items():
            for stat, value in st.items():
                row[f"stats/{feat}/{stat}"] = value
        return row

    def write(self) -> None:
        """The data, episode index, tasks, info.json and stats.json of the added episodes."""

        root, camera_key = self.root, self.plan.camera_key
        tables.write_data(self.frame_columns, root / DATA_PATH.format(chunk_index=0, file_index=0))
        tables.write_episodes(self.rows, root / EPISODES_PATH.format(chunk_index=0, file_index=0))
        tables.write_tasks(self.tasks, root / TASKS_PATH)
        video = root / VIDEO_PATH.format(video_key=camera_key, chunk_index=0, file_index=0)
        features = export_features(self.state_dim, self.shape, camera_key,
                                   video_info(video, self.plan.codec, self.plan.gop))
        write_json(root / INFO_PATH, export_info(self.fps, features, len(self.rows), self.total,
                                                 len(self.tasks), self.plan.robot_type))
        everything = {k: np.concatenate([c[k] for c in self.frame_columns])
                      for k in STATS_COLUMNS}
        write_json(root / STATS_PATH, {**_column_stats(everything),
                                       camera_key: _image_stats(np.concatenate(self.image_sample))})


def _frames_and_actions(n: int, ep: Episode, last_frame: str):
    """frames, states, float32 actions and the pad flags of the frames written for `ep`:
    T + 1 frames with a hold action last ("pad"), or the first T ("drop")."""
    t = ep.num_steps
    frames = np.asarray(ep.frames)
    states = np.asarray(ep.states, dtype=np.float32)
    actions = np.asarray(ep.actions, dtype=np.float32)
    if last_frame == "pad":
        hold = np.zeros((1, 7), dtype=np.float32)
        hold[0, 6] = actions[-1, 6] if t else 1.0
        actions = np.concatenate([actions, hold])
        pad = np.zeros(t + 1, dtype=bool)
        pad[-1] = True
    else:
        if t == 0:
            raise DataError(f"episode {n} has no action; last_frame='drop' leaves no frame")
        frames, states = frames[:t], states[:t]
        pad = np.zeros(t, dtype=bool)
    return frames, states, actions, pad


def _column_stats(columns: Mapping[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    return {k: _feature_stats(columns[k] if columns[k].ndim == 2 else columns[k][:, None])
            for k in STATS_COLUMNS}


def _feature_stats(x: np.ndarray) -> dict[str, Any]:
    """LeRobot-style stats over axis 0 of a (N, ...) array."""
    x = np.asarray(x, dtype=np.float64)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0),
           "count": np.array([len(x)])}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=0)
    return {k: np.atleast_1d(v).tolist() for k, v in out.items()}


def _image_stats(frames: np.ndarray) -> dict[str, Any]:
    """Per-channel stats in [0, 1], shape (3, 1, 1) as LeRobot stores them."""
    step = max(1, len(frames) // 100)
    px = np.asarray(frames[::step], dtype=np.float64).reshape(-1, 3) / 255.0
    out = {"min": px.min(0), "max": px.max(0), "mean": px.mean(0), "std": px.std(0)}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(px, q, axis=0)
    res = {k: v.reshape(3, 1, 1).tolist() for k, v in out.items()}
    res["count"] = [int(len(frames))]
    return res


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")
