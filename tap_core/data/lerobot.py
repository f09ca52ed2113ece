"""LeRobot v3.0 datasets in and out, with pyarrow and PyAV only (lerobot is not a dependency).

Layout written and read (LeRobot 0.6 `codebase_version` "v3.0")::

    meta/info.json                          fps, features, totals, path templates, splits
    meta/stats.json                         per feature: min / max / mean / std / count / q01..q99
    meta/tasks.parquet                      task string (index "task") -> task_index
    meta/episodes/chunk-000/file-000.parquet  one row per episode (ranges into data and videos)
    data/chunk-000/file-000.parquet         one row per frame
    videos/<camera key>/chunk-000/file-000.mp4  the episodes of a camera, one after the other

Frames and actions. A workbench `Episode` holds T+1 observations and T actions; every LeRobot
frame carries an action. `export_lerobot(..., last_frame="pad")` (the default) keeps all T+1
observations and gives the final one a *hold* action (zero translation and rotation, the last
gripper command: the robot stays where it is), marked by the frame columns
`tap.action_is_pad` = True and `next.done` = True. `last_frame="drop"` writes T frames
instead (the final observation is lost). On import a padded final action is removed again,
so a round trip gives back the same arrays; for a foreign dataset of N frames the last
frame's action has no next observation and is dropped (N frames, N - 1 actions).

Import. The task string becomes the instruction. `source` is "expert" for an instructed
episode and "play" for one with an empty task string (an exported workbench episode keeps its
own source through the `tap.source` column). `meta["success"]` comes from an episode-level
`tap.success` / `success` / `is_success` column, else from a `next.success` frame column (True
at any frame: LeRobot's evaluation counts an episode as a success once it succeeded), and is
absent when the dataset says nothing: such an episode is neither a success nor a failure.

Video. Exports are AV1 (libsvtav1, as LeRobot writes by default) when PyAV has that
encoder, else H.264 (libx264), yuv420p, a keyframe every `gop` frames, single-threaded
encoders: the same episodes give the same bytes. Frames of each episode are placed at
pts = (frame offset in the file) / fps, so LeRobot's `from_timestamp + timestamp` lookup hits
them exactly. Import decodes H.264, AV1 (libdav1d) or anything else FFmpeg reads, by
timestamp range, and also LeRobot `image` features (PNG/JPEG bytes in the data parquet).
Segmentation maps are not exported (a lossy video would corrupt category ids).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import string
import uuid
from collections.abc import Iterable, Mapping
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from tap_core.data.episode import EPISODES_DIR, SOURCES, Episode, write_episode
from tap_core.errors import ConfigError, DataError, TapError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_PATH = "meta/info.json"
FPS_RANGE = (0.1, 1000.0)  # what an imported dataset's fps may be
TEMPLATE_FIELDS = ("chunk_index", "file_index", "episode_index", "episode_chunk", "video_key")
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
DEFAULT_CAMERA_KEY = "observation.images.image"
ACTION_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz", "gripper")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
# LeRobot's own frame columns (lerobot.utils.constants.DEFAULT_FEATURES)
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
SUCCESS_COLUMNS = ("tap.success", "success", "is_success", "episode_success")
# encoder name -> (codec options); single-threaded for byte-identical outputs
_CODEC_OPTIONS = {
    "libsvtav1": {"crf": "30", "preset": "8", "svtav1-params": "lp=1"},
    "libaom-av1": {"crf": "30", "cpu-used": "8", "row-mt": "0", "threads": "1"},
    "libx264": {"crf": "18", "preset": "medium", "bf": "0", "threads": "1"},
}
_CODEC_ALIASES = {"h264": "libx264", "av1": "libsvtav1", "svtav1": "libsvtav1", "aom": "libaom-av1"}


# ----- small helpers ---------------------------------------------------------------------------
def _pa():
    import pyarrow as pa
    import pyarrow.parquet as pq

    return pa, pq


def _state_names(dim: int) -> list[str]:
    from tap_core.sim import STATE_DIM

    if dim != STATE_DIM:
        return [f"state_{i}" for i in range(dim)]
    return ["ee_x", "ee_y", "ee_z", "ee_rx", "ee_ry", "ee_rz", "gripper_opening",
            "waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"]


def available_video_codecs() -> list[str]:
    """The export encoders PyAV offers here, in order of preference (AV1 first)."""
    import av

    have = set(av.codecs_available)
    return [c for c in ("libsvtav1", "libaom-av1", "libx264") if c in have]


def default_video_codec() -> str:
    """AV1 (libsvtav1, LeRobot's default) where PyAV has an AV1 encoder, else H.264."""
    codecs = available_video_codecs()
    if not codecs:
        raise ConfigError("PyAV offers neither an AV1 encoder nor libx264")
    return codecs[0]


def _resolve_codec(codec: str | None) -> str:
    if codec in (None, "auto"):
        return default_video_codec()
    name = _CODEC_ALIASES.get(codec, codec)
    if name not in _CODEC_OPTIONS:
        raise ConfigError(f"codec={codec!r} is not supported; use one of "
                          f"{sorted(_CODEC_OPTIONS) + sorted(_CODEC_ALIASES)} or 'auto'")
    if name not in available_video_codecs():
        raise ConfigError(f"codec {name!r} is not available in this PyAV build; "
                          f"available: {available_video_codecs()}")
    return name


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


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=4) + "\n")


# ----- video -----------------------------------------------------------------------------------
class _VideoWriter:
    """Episodes of one camera appended to MP4 files that roll over at a size limit."""

    def __init__(self, root: Path, key: str, fps: int, size: tuple[int, int], codec: str,
                 gop: int, limit_mb: float):
        self.root, self.key, self.fps, self.codec, self.gop = root, key, fps, codec, gop
        self.h, self.w = size
        self.limit_bytes = limit_mb * 1024 * 1024
        self.file_index = self.frames_in_file = self.bytes_in_file = 0
        self.container = self.stream = None
        self.path: Path | None = None

    def _open(self) -> None:
        import av

        self.path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=0,
                                                  file_index=self.file_index)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(self.path), "w", options={"fflags": "+bitexact"})
        opts = {**_CODEC_OPTIONS[self.codec], "g": str(self.gop)}
        self.stream = self.container.add_stream(self.codec, rate=self.fps, options=opts)
        self.stream.width, self.stream.height, self.stream.pix_fmt = self.w, self.h, "yuv420p"
        self.stream.time_base = Fraction(1, self.fps)
        self.stream.codec_context.options = {**opts, "flags": "+bitexact"}
        self.frames_in_file = self.bytes_in_file = 0

    def _close(self) -> None:
        if self.container is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
            self.container = self.stream = None

    def add_episode(self, frames: np.ndarray) -> dict[str, Any]:
        """Append an episode; returns its chunk/file index and from/to timestamps."""
        import av

        if self.container is not None and self.bytes_in_file >= self.limit_bytes:
            self._close()
            self.file_index += 1
        if self.container is None:
            self._open()
        start = self.frames_in_file
        for frame in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            # one swscale thread: a reformatter's slice threads, alive when another thread
            # forks (ffmpeg, process pools), deadlock the child
            vf = vf.reformat(format="yuv420p", threads=1)
            vf.pts = self.frames_in_file
            self.frames_in_file += 1
            for packet in self.stream.encode(vf):
                self.bytes_in_file += packet.size
                self.container.mux(packet)
        p = f"videos/{self.key}/"
        return {p + "chunk_index": 0, p + "file_index": self.file_index,
                p + "from_timestamp": start / self.fps,
                p + "to_timestamp": self.frames_in_file / self.fps}

    def close(self) -> None:
        self._close()


def _video_info(path: Path, codec: str, gop: int) -> dict[str, Any]:
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        info = {"video.height": s.height, "video.width": s.width,
                "video.codec": s.codec.canonical_name,
                "video.pix_fmt": s.pix_fmt, "video.fps": int(s.base_rate),
                "video.channels": 3, "has_audio": False}
    opts = _CODEC_OPTIONS[codec]
    info.update({"video.g": gop, "video.crf": int(opts["crf"]),
                 "video.preset": opts.get("preset"), "video.fast_decode": 0,
                 "is_depth_map": False})
    return info


# ----- export ------------------------------------------------------------------------------------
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
    "drop" (see the module docstring). episode_columns: extra episode-level columns by the
    episode's position in `episodes` (e.g. {3: {"tap.failure_category": "semantic",
    "tap.failure_subtype": "wrong_object", "tap.suggestion": "..."}}); values must be
    JSON scalars or strings. Each episode also gets `tap.task`, `tap.source`, `tap.seed`,
    `tap.meta` (its meta as JSON) and, where its meta has one, `tap.success`.

    The dataset is built in a temporary folder next to `out_dir` and renamed into place, so a
    failure leaves no partial dataset. An existing `out_dir` is refused unless overwrite."""
    pa, pq = _pa()
    import pandas as pd

    if last_frame not in ("pad", "drop"):
        raise ConfigError(f"last_frame={last_frame!r} must be 'pad' or 'drop'")
    if not isinstance(gop, int) or gop < 1:
        raise ConfigError(f"gop={gop!r} must be an integer >= 1")
    if not camera_key or "/" in camera_key:
        raise ConfigError(f"camera_key={camera_key!r} must be a non-empty name without '/'")
    vcodec = _resolve_codec(codec)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner at info level
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise DataError(f"{out} already exists and is not empty; refusing to overwrite it")
    extra = {int(k): dict(v) for k, v in (episode_columns or {}).items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:6]}"
    tmp.mkdir()
    try:
        _export(episodes, tmp, fps, robot_type, camera_key, vcodec, gop, last_frame, extra,
                pa, pq, pd)
        if out.exists():
            shutil.rmtree(out)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _export(episodes, root: Path, fps, robot_type, camera_key, vcodec, gop, last_frame, extra,
            pa, pq, pd) -> None:
    tasks: dict[str, int] = {}
    data_tables: list = []
    ep_rows: list[dict[str, Any]] = []
    all_state, all_action, all_ts, all_fi, all_ei, all_idx, all_ti = [], [], [], [], [], [], []
    image_sample: list[np.ndarray] = []
    video: _VideoWriter | None = None
    shape = state_dim = None
    total = 0
    n = -1
    for n, ep in enumerate(episodes):
        if not isinstance(ep, Episode):
            raise DataError(f"episode {n} is a {type(ep).__name__}, not an Episode")
        if fps is None:
            fps = ep.control_hz
        if abs(ep.control_hz - fps) > 1e-6:
            raise DataError(f"episode {n} runs at {ep.control_hz} Hz but the dataset at {fps} Hz "
                            "(LeRobot datasets have one fps; resample first)")
        if n == 0:
            if abs(fps - round(fps)) > 1e-6 or round(fps) < 1:
                raise ConfigError(f"fps={fps} must be a positive integer for LeRobot")
            fps = int(round(fps))
            shape, state_dim = ep.frames.shape[1:], ep.states.shape[1]
            if shape[0] % 2 or shape[1] % 2:
                raise DataError(f"frames of {shape[1]}x{shape[0]} px: yuv420p needs even sides")
            video = _VideoWriter(root, camera_key, fps, shape[:2], vcodec, gop,
                                 VIDEO_FILES_SIZE_IN_MB)
        if ep.frames.shape[1:] != shape:
            raise DataError(f"episode {n} has frames {ep.frames.shape[1:]}, episode 0 {shape}: "
                            "one camera feature needs one frame size")
        if ep.states.shape[1] != state_dim:
            raise DataError(f"episode {n} has state dim {ep.states.shape[1]}, episode 0 "
                            f"{state_dim}")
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
        length = len(actions)
        task = ep.instruction
        task_index = tasks.setdefault(task, len(tasks))
        fi = np.arange(length, dtype=np.int64)
        ts = (fi / fps).astype(np.float32)
        done = np.zeros(length, dtype=bool)
        done[-1] = True
        index = np.arange(total, total + length, dtype=np.int64)
        cols = {
            "observation.state": pa.FixedSizeListArray.from_arrays(
                pa.array(states.reshape(-1), pa.float32()), state_dim),
            "action": pa.FixedSizeListArray.from_arrays(
                pa.array(actions.reshape(-1), pa.float32()), 7),
            "next.done": pa.array(done),
            "tap.action_is_pad": pa.array(pad),
            "timestamp": pa.array(ts, pa.float32()),
            "frame_index": pa.array(fi),
            "episode_index": pa.array(np.full(length, n, dtype=np.int64)),
            "index": pa.array(index),
            "task_index": pa.array(np.full(length, task_index, dtype=np.int64)),
        }
        data_tables.append(pa.table(cols))
        vinfo = video.add_episode(frames)
        ep_stats = {
            "observation.state": _feature_stats(states), "action": _feature_stats(actions),
            "timestamp": _feature_stats(ts[:, None]), "frame_index": _feature_stats(fi[:, None]),
            "episode_index": _feature_stats(np.full((length, 1), n)),
            "index": _feature_stats(index[:, None]),
            "task_index": _feature_stats(np.full((length, 1), task_index)),
            camera_key: _image_stats(frames),
        }
        row: dict[str, Any] = {
            "episode_index": n, "tasks": [task], "length": length,
            "data/chunk_index": 0, "data/file_index": 0,
            "dataset_from_index": total, "dataset_to_index": total + length,
            **vinfo,
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            "tap.task": ep.task, "tap.source": ep.source, "tap.seed": int(ep.seed),
            "tap.meta": json.dumps(ep.meta, sort_keys=True, default=_json_default),
        }
        if "success" in ep.meta and ep.meta["success"] is not None:
            row["tap.success"] = bool(ep.meta["success"])
        for key, value in extra.get(n, {}).items():
            if key in row and not key.startswith("tap."):
                raise ConfigError(f"episode column {key!r} would replace a LeRobot column")
            row[key] = value
        for feat, st in ep_stats.items():
            for stat, value in st.items():
                row[f"stats/{feat}/{stat}"] = value
        ep_rows.append(row)
        all_state.append(states)
        all_action.append(actions)
        all_ts.append(ts)
        all_fi.append(fi)
        all_ei.append(np.full(length, n))
        all_idx.append(index)
        all_ti.append(np.full(length, task_index))
        image_sample.append(frames[:: max(1, length // 10)])
        total += length
    if n < 0:
        raise DataError("no episodes to export")
    unknown = sorted(set(extra) - set(range(n + 1)))
    if unknown:
        raise ConfigError(f"episode_columns names episodes {unknown}, but only 0..{n} exist")
    video.close()

    # data
    data = pa.concat_tables(data_tables)
    path = root / DATA_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_by_episode(pq, data, path)
    # episodes metadata: union of the columns, missing values null
    keys: list[str] = []
    for row in ep_rows:
        keys += [k for k in row if k not in keys]
    try:
        episodes_table = pa.table({k: [row.get(k) for row in ep_rows] for k in keys})
    except (pa.ArrowInvalid, pa.ArrowTypeError) as err:
        raise ConfigError(f"episode_columns values of one column must share a type: {err}") from err
    path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(episodes_table, path, compression="snappy")
    # tasks
    df = pd.DataFrame({"task_index": list(tasks.values())},
                      index=pd.Index(list(tasks), name="task"))
    df.to_parquet(root / TASKS_PATH)
    # info and stats
    features = {
        "observation.state": {"dtype": "float32", "shape": [state_dim],
                              "names": _state_names(state_dim)},
        "action": {"dtype": "float32", "shape": [7], "names": list(ACTION_NAMES)},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        "tap.action_is_pad": {"dtype": "bool", "shape": [1], "names": None},
        camera_key: {"dtype": "video", "shape": [int(shape[0]), int(shape[1]), 3],
                     "names": ["height", "width", "channels"],
                     "info": _video_info(root / VIDEO_PATH.format(
                         video_key=camera_key, chunk_index=0, file_index=0), vcodec, gop)},
        **DEFAULT_FEATURES,
    }
    info = {
        "codebase_version": CODEBASE_VERSION, "fps": fps, "features": features,
        "total_episodes": n + 1, "total_frames": total, "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB, "data_path": DATA_PATH,
        "video_path": VIDEO_PATH, "robot_type": robot_type, "splits": {"train": f"0:{n + 1}"},
    }
    _write_json(root / INFO_PATH, info)
    stats = {
        "observation.state": _feature_stats(np.concatenate(all_state)),
        "action": _feature_stats(np.concatenate(all_action)),
        "timestamp": _feature_stats(np.concatenate(all_ts)[:, None]),
        "frame_index": _feature_stats(np.concatenate(all_fi)[:, None]),
        "episode_index": _feature_stats(np.concatenate(all_ei)[:, None]),
        "index": _feature_stats(np.concatenate(all_idx)[:, None]),
        "task_index": _feature_stats(np.concatenate(all_ti)[:, None]),
        camera_key: _image_stats(np.concatenate(image_sample)),
    }
    _write_json(root / STATS_PATH, stats)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def _write_by_episode(pq, table, path: Path) -> None:
    """One parquet row group per episode, as LeRobot writes its data files."""
    ei = table.column("episode_index").to_numpy()
    starts = np.concatenate(([0], np.nonzero(np.diff(ei))[0] + 1))
    stops = np.append(starts[1:], len(ei))
    with pq.ParquetWriter(str(path), table.schema, compression="snappy") as writer:
        for a, b in zip(starts, stops, strict=True):
            writer.write_table(table.slice(int(a), int(b - a)))


# ----- reading ---------------------------------------------------------------------------------
def _named_errors(fn):
    """A dataset is data: whatever a malformed one makes a library raise becomes a DataError
    naming the dataset (the project's own errors pass through)."""
    import functools

    @functools.wraps(fn)
    def wrapped(path, *args, **kwargs):
        pa, _ = _pa()
        try:
            return fn(path, *args, **kwargs)
        except TapError:
            raise
        except (ValueError, TypeError, KeyError, IndexError, AttributeError, OverflowError,
                RecursionError, OSError, UnicodeError, NotImplementedError,
                pa.ArrowException) as err:
            raise DataError(f"{path} is not a readable LeRobot v3.0 dataset: "
                            f"{type(err).__name__}: {str(err)[:200]}") from err

    return wrapped


def _load_info(root: Path) -> dict[str, Any]:
    path = root / INFO_PATH
    if path.is_symlink():
        raise DataError(f"{path} is a symbolic link; a dataset's info.json must be its own")
    if not root.is_dir():
        raise DataError(f"LeRobot dataset folder {root} does not exist")
    if not path.is_file():
        raise DataError(f"{path} is missing: {root} is not a LeRobot dataset")
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as err:
        raise DataError(f"{path} is not valid JSON: {err}") from err
    if not isinstance(info, dict):
        raise DataError(f"{path} must hold a JSON object")
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        raise DataError(f"{path}: codebase_version {version!r} is not supported; only "
                        f"{CODEBASE_VERSION!r} (convert older datasets with LeRobot's "
                        "convert_dataset_v21_to_v30)")
    for key in ("fps", "features", "data_path"):
        if key not in info:
            raise DataError(f"{path} lacks {key!r}")
    if not isinstance(info["features"], dict):
        raise DataError(f"{path}: 'features' must be a mapping")
    fps = info["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or \
            not FPS_RANGE[0] <= fps <= FPS_RANGE[1]:
        raise DataError(f"{path}: fps {fps!r} must be a number in [{FPS_RANGE[0]:g}, "
                        f"{FPS_RANGE[1]:g}]")
    _check_template(info["data_path"], "data_path", path)
    if info.get("video_path") is not None:
        _check_template(info["video_path"], "video_path", path)
    for key in ("total_episodes", "total_frames", "total_tasks"):
        value = info.get(key, 0)
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**40:
            raise DataError(f"{path}: {key} {value!r:.40} must be a whole number >= 0")
    if not isinstance(info.get("robot_type") or "", str):
        raise DataError(f"{path}: robot_type must be text")
    for name, feat in info["features"].items():
        _check_feature(name, feat, path)
    return info


def _check_feature(name: str, feat: Any, where: Path) -> None:
    """A features entry: an object with a dtype name and a shape of whole numbers."""
    if not isinstance(feat, dict) or not isinstance(feat.get("dtype"), str):
        raise DataError(f"{where}: feature {name!r:.60} must be an object with a dtype name")
    shape = feat.get("shape", [])
    if not isinstance(shape, list) or len(shape) > 4 or any(
            isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= 65536 for d in shape):
        raise DataError(f"{where}: feature {name!r:.60} has shape {shape!r:.60}; give up to 4 "
                        "whole numbers in [0, 65536]")
    names = feat.get("names")
    if names is not None and not isinstance(names, (list, dict)):
        raise DataError(f"{where}: feature {name!r:.60} has names {names!r:.60}, not a list")
    if not isinstance(feat.get("info") or {}, dict):
        raise DataError(f"{where}: feature {name!r:.60} has an info that is not an object")


def _check_template(template: Any, key: str, where: Path) -> None:
    """A path template of info.json may name only the fields the v3.0 format defines, with an
    integer format at most ({chunk_index:03d}); attribute or index access is refused."""
    if not isinstance(template, str) or not template or len(template) > 512:
        raise DataError(f"{where}: {key} must be a path template string, got {template!r:.80}")
    try:
        parts = list(string.Formatter().parse(template))
    except ValueError as err:
        raise DataError(f"{where}: {key} {template!r} is not a path template: {err}") from err
    for _, field, spec, conversion in parts:
        if field is None:
            continue
        if field not in TEMPLATE_FIELDS or conversion or not re.fullmatch(r"(0?\d{0,2}d)?",
                                                                           spec or ""):
            raise DataError(f"{where}: {key} {template!r} may only use "
                            f"{', '.join('{' + f + '}' for f in TEMPLATE_FIELDS)} (with an "
                            f"integer format such as :03d); {{{field}}} is not one of them")


def _inside(root: Path, template: str, **fields: Any) -> Path:
    """The dataset file a checked template names, confined to `root`: no absolute path, no
    `..`, no symlink leading out. Which outside paths exist is never told."""
    rel = Path(template.format(**{k: (v if k == "video_key" else int(v))
                                  for k, v in fields.items()}))
    if rel.is_absolute() or ".." in rel.parts:
        raise DataError(f"{root / INFO_PATH}: a path template names {str(rel)[:120]!r}, which "
                        "lies outside the dataset folder; refused")
    return _confined(root, root / rel)


def _confined(root: Path, path: Path) -> Path:
    """`path` resolved, if it stays inside the dataset `root` (a symlink may not lead out)."""
    full = path.resolve()
    if not full.is_relative_to(root.resolve()):
        raise DataError(f"{path} leads outside the dataset folder {root}; refused")
    return full


def _read_parquet(path: Path):
    _, pq = _pa()
    if not path.is_file():
        raise DataError(f"{path} is missing")
    try:
        return pq.read_table(path)
    except Exception as err:  # pyarrow raises several types for a corrupt file
        raise DataError(f"{path} is not a readable parquet file: {err}") from err


def _episodes_table(root: Path):
    files = [_confined(root, f)
             for f in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))]
    if not files:
        raise DataError(f"{root / 'meta' / 'episodes'} holds no "
                        "chunk-XXX/file-XXX.parquet: the episode index is missing")
    pa, _ = _pa()
    tables = [_read_parquet(f) for f in files]
    try:
        table = pa.concat_tables(tables, promote_options="permissive")
    except pa.ArrowInvalid as err:
        raise DataError(f"episode files under {root / 'meta' / 'episodes'} disagree: {err}") from err
    for col in ("episode_index", "length", "dataset_from_index", "dataset_to_index"):
        if col not in table.column_names:
            raise DataError(f"{files[0]} lacks the column {col!r}")
    return table


def _camera_keys(features: dict[str, Any]) -> list[str]:
    return [k for k, f in features.items()
            if isinstance(f, dict) and f.get("dtype") in ("video", "image")]


@_named_errors
def read_lerobot_info(path: str | os.PathLike) -> dict[str, Any]:
    """A summary of a LeRobot v3.0 dataset for a page: episodes, frames, fps, cameras,
    features (name -> dtype and shape), tasks, robot type and video codecs."""
    root = Path(path)
    info = _load_info(root)
    feats = info["features"]
    cameras = _camera_keys(feats)
    tasks: list[str] = []
    tasks_path = _confined(root, root / TASKS_PATH)
    if tasks_path.is_file():
        table = _read_parquet(tasks_path)
        col = "task" if "task" in table.column_names else (
            "__index_level_0__" if "__index_level_0__" in table.column_names else None)
        if col:
            tasks = [str(t) for t in table.column(col).to_pylist()]
    return {
        "path": str(root),
        "codebase_version": info["codebase_version"],
        "episodes": int(info.get("total_episodes", 0)),
        "frames": int(info.get("total_frames", 0)),
        "tasks": tasks,
        "total_tasks": int(info.get("total_tasks", len(tasks))),
        "fps": info["fps"],
        "robot_type": info.get("robot_type"),
        "cameras": cameras,
        "video_codecs": {k: (feats[k].get("info") or {}).get("video.codec")
                         for k in cameras if feats[k].get("dtype") == "video"},
        "features": {k: {"dtype": f.get("dtype"), "shape": list(f.get("shape") or [])}
                     for k, f in feats.items() if isinstance(f, dict)},
    }


class _VideoReader:
    """Decode frames by timestamp from MP4 files, keeping the last container open."""

    def __init__(self, size: tuple[int, int] | None):
        self.size = size  # (height, width) or None
        self._path: Path | None = None
        self._container = None

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
            self._container = None

    def frames(self, path: Path, timestamps: np.ndarray, tolerance: float) -> np.ndarray:
        import av

        if not path.is_file():
            raise DataError(f"video file {path} is missing")
        if self._path != path:
            self.close()
            try:
                self._container = av.open(str(path))
            except (av.error.FFmpegError, OSError) as err:
                raise DataError(f"cannot open video {path}: {err}") from err
            self._path = path
        c = self._container
        if not c.streams.video:
            raise DataError(f"{path} has no video stream")
        stream = c.streams.video[0]
        first, last = float(timestamps.min()), float(timestamps.max())
        want = np.sort(timestamps)
        out: list[np.ndarray] = [None] * len(timestamps)  # type: ignore[list-item]
        order = np.argsort(timestamps, kind="stable")
        got_ts: list[float] = []
        got: list[np.ndarray] = []
        try:
            c.seek(max(0, int(first / stream.time_base) - 1), backward=True, any_frame=False,
                   stream=stream)
            for frame in c.decode(stream):
                if frame.pts is None:
                    continue
                ts = float(frame.pts * stream.time_base)
                if ts < first - tolerance:
                    continue
                size = {} if self.size is None else {"width": self.size[1], "height": self.size[0]}
                rgb = frame.reformat(format="rgb24", interpolation="AREA", threads=1, **size)
                got.append(rgb.to_ndarray())  # threads=1: see _VideoWriter.add_episode
                got_ts.append(ts)
                if ts >= last - tolerance:
                    break
        except av.error.FFmpegError as err:
            raise DataError(f"cannot decode {path}: {err}") from err
        if not got:
            raise DataError(f"{path}: no frame near timestamps {first:.4f}..{last:.4f} s "
                            "(the episode lies outside the video)")
        got_arr = np.asarray(got_ts)
        for j, ts in zip(order, want, strict=True):
            k = int(np.argmin(np.abs(got_arr - ts)))
            if abs(got_arr[k] - ts) > tolerance:
                raise DataError(f"{path}: no frame at {ts:.4f} s (nearest {got_arr[k]:.4f} s, "
                                f"tolerance {tolerance:.4f} s): the episode's timestamps lie "
                                "outside the video's range")
            out[j] = got[k]
        return np.stack(out)


def _decode_images(values: list, key: str, path: Path, size) -> np.ndarray:
    import io

    from PIL import Image

    out = []
    for v in values:
        data = v.get("bytes") if isinstance(v, dict) else v
        if data is None:
            raise DataError(f"{path}: image feature {key!r} holds no embedded bytes")
        img = Image.open(io.BytesIO(data)).convert("RGB")
        if size is not None:
            img = img.resize((size[1], size[0]), Image.BILINEAR)
        out.append(np.asarray(img, dtype=np.uint8))
    return np.stack(out)


def _fixed(col, rows: int, width: int, name: str, path: Path) -> np.ndarray:
    """A list / fixed-size-list column as a float32 (rows, width) array."""
    try:
        flat = col.combine_chunks().flatten().to_numpy(zero_copy_only=False)
    except Exception as err:
        raise DataError(f"{path}: column {name!r} is not a list of numbers: {err}") from err
    if flat.size != rows * width:
        raise DataError(f"{path}: column {name!r} has {flat.size} values for {rows} frames; "
                        f"info.json says shape [{width}]")
    return flat.astype(np.float32).reshape(rows, width)


def _as_size(image_size) -> tuple[int, int] | None:
    if image_size is None:
        return None
    if isinstance(image_size, int):
        image_size = (image_size, image_size)
    h, w = (int(v) for v in image_size)
    if not (8 <= h <= 4096 and 8 <= w <= 4096):
        raise ConfigError(f"image_size={image_size} must be in [8, 4096] pixels")
    return h, w


# ----- import ------------------------------------------------------------------------------------
@_named_errors
def import_lerobot(
    path: str | os.PathLike,
    out_root: str | os.PathLike,
    *,
    camera_key: str | None = None,
    image_size: int | tuple[int, int] | None = None,
    episodes: Iterable[int] | None = None,
    source: str | None = None,
    tolerance_s: float | None = None,
    name_prefix: str = "lerobot",
) -> list[Path]:
    """Convert a LeRobot v3.0 dataset into workbench episodes under `out_root/episodes/`.

    camera_key: the camera to use (default: observation.images.image if present, else the
    first camera in info.json). image_size: resize frames to (h, w) (an int = square).
    episodes: only these episode indices. source: force one of SOURCES for every episode
    (default: see the module docstring). tolerance_s: how far a decoded frame may be from
    the requested timestamp (default 0.4 / fps). Episodes are written as
    `<name_prefix>-<episode_index:06d>`; existing names are refused (DataError), and every
    episode is validated before the first one is written. Returns the episode folders."""
    pa, _ = _pa()
    root = Path(path)
    info = _load_info(root)
    fps = float(info["fps"])
    feats = info["features"]
    size = _as_size(image_size)
    if source is not None and source not in SOURCES:
        raise ConfigError(f"source={source!r} must be one of {SOURCES}")
    tol = 0.4 / fps if tolerance_s is None else float(tolerance_s)
    cameras = _camera_keys(feats)
    if camera_key is None:
        if not cameras:
            raise DataError(f"{root / INFO_PATH} declares no video or image feature")
        camera_key = DEFAULT_CAMERA_KEY if DEFAULT_CAMERA_KEY in cameras else cameras[0]
    elif camera_key not in cameras:
        raise DataError(f"{root / INFO_PATH}: camera {camera_key!r} is not a feature; "
                        f"cameras: {cameras}")
    cam = feats[camera_key]
    if "action" not in feats:
        raise DataError(f"{root / INFO_PATH} declares no 'action' feature")
    act_shape = list(feats["action"].get("shape") or [])
    if act_shape != [7]:
        raise DataError(f"{root / INFO_PATH}: action shape {act_shape} is not [7]: the workbench "
                        "takes 7-D delta-EE actions (dx, dy, dz, axis-angle, gripper)")
    state_dim = None
    if "observation.state" in feats:
        shp = list(feats["observation.state"].get("shape") or [])
        if len(shp) != 1:
            raise DataError(f"{root / INFO_PATH}: observation.state shape {shp} is not 1-D")
        state_dim = int(shp[0])
    cam_shape = list(cam.get("shape") or [])
    if len(cam_shape) != 3:
        raise DataError(f"{root / INFO_PATH}: camera {camera_key!r} shape {cam_shape} is not 3-D")
    names = cam.get("names") or ["height", "width", "channels"]
    if list(names)[:1] == ["channels"]:  # (C, H, W) layout
        cam_hw = (int(cam_shape[1]), int(cam_shape[2]))
    else:
        cam_hw = (int(cam_shape[0]), int(cam_shape[1]))

    # tasks
    task_of: dict[int, str] = {}
    tasks_path = _confined(root, root / TASKS_PATH)
    if int(info.get("total_tasks", 1)) > 0 or tasks_path.exists():
        t = _read_parquet(tasks_path)
        col = next((c for c in ("task", "__index_level_0__") if c in t.column_names), None)
        if col is None or "task_index" not in t.column_names:
            raise DataError(f"{tasks_path} lacks the 'task' index or the 'task_index' column")
        task_of = {int(i): str(s) for i, s in zip(t.column("task_index").to_pylist(),
                                                  t.column(col).to_pylist(), strict=True)}

    eps = _episodes_table(root)
    ep_cols = eps.column_names
    rows = eps.to_pylist()
    rows.sort(key=lambda r: r["episode_index"])
    if episodes is not None:
        wanted = {int(e) for e in episodes}
        missing = wanted - {int(r["episode_index"]) for r in rows}
        if missing:
            raise DataError(f"{root}: episodes {sorted(missing)} are not in the dataset")
        rows = [r for r in rows if int(r["episode_index"]) in wanted]
    standard = {"episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index",
                "data/chunk_index", "data/file_index", "meta/episodes/chunk_index",
                "meta/episodes/file_index"}
    extra_cols = [c for c in ep_cols if c not in standard and not c.startswith(("stats/", "videos/"))
                  and not c.startswith("tap.")]

    indices = [int(r["episode_index"]) for r in rows]
    dupes = sorted({i for i in indices if indices.count(i) > 1}) if len(set(indices)) < len(
        indices) else []
    if dupes:
        raise DataError(f"{root / 'meta' / 'episodes'} lists episodes {dupes[:10]} more than "
                        "once; nothing was imported")
    names = [f"{name_prefix}-{i:06d}" for i in indices]
    taken = [n for n in names if (Path(out_root) / EPISODES_DIR / n).exists()]
    if taken:
        raise DataError(f"episodes {taken[:5]} already exist under {Path(out_root) / EPISODES_DIR}"
                        "; nothing was imported (remove them or use another name prefix)")
    # One episode in memory at a time, written to a staging folder that is renamed into place
    # only when every episode converted: a failed import leaves nothing behind.
    staging = Path(out_root) / f".import-{uuid.uuid4().hex[:8]}"
    data_cache: dict[Path, Any] = {}
    reader = _VideoReader(size)
    try:
        for row in rows:
            name, ep = _import_episode(root, info, row, camera_key, cam, cam_hw, state_dim,
                                       task_of, data_cache, reader, tol, size, source,
                                       extra_cols, name_prefix, pa)
            write_episode(staging, ep, name=name)
            del ep
        final = Path(out_root) / EPISODES_DIR
        final.mkdir(parents=True, exist_ok=True)
        out = []
        for name in names:
            os.rename(staging / EPISODES_DIR / name, final / name)
            out.append(final / name)
        return out
    finally:
        reader.close()
        shutil.rmtree(staging, ignore_errors=True)


def _import_episode(root, info, row, camera_key, cam, cam_hw, state_dim, task_of, data_cache,
                    reader, tol, size, source, extra_cols, name_prefix, pa):
    pc = __import__("pyarrow.compute", fromlist=["compute"])
    fps = float(info["fps"])
    ei = int(row["episode_index"])
    chunk = int(row.get("data/chunk_index") or 0)
    file = int(row.get("data/file_index") or 0)
    dpath = _inside(root, info["data_path"], chunk_index=chunk, file_index=file,
                    episode_index=ei, episode_chunk=chunk)
    if dpath not in data_cache:
        data_cache.clear()  # one data file in memory at a time (episodes are sorted)
        data_cache[dpath] = _read_parquet(dpath)
    table = data_cache[dpath]
    for col in ("episode_index", "frame_index", "action"):
        if col not in table.column_names:
            raise DataError(f"{dpath} lacks the column {col!r}")
    sub = table.filter(pc.equal(table.column("episode_index"), ei))
    sub = sub.sort_by("frame_index")
    n = sub.num_rows
    length = int(row["length"])
    if n != length:
        raise DataError(f"{dpath}: episode {ei} has {n} frames, the episode index says {length}")
    if n < 2:
        raise DataError(f"{dpath}: episode {ei} has {n} frame(s); at least 2 are needed")
    if "index" in sub.column_names:
        idx = sub.column("index").to_numpy()
        lo, hi = int(row["dataset_from_index"]), int(row["dataset_to_index"])
        if int(idx[0]) != lo or int(idx[-1]) != hi - 1:
            raise DataError(f"{dpath}: episode {ei} spans index {idx[0]}..{idx[-1]}, the episode "
                            f"index says {lo}..{hi - 1}")
    actions = _fixed(sub.column("action"), n, 7, "action", dpath)
    if state_dim is not None:
        if "observation.state" not in sub.column_names:
            raise DataError(f"{dpath} lacks the column 'observation.state'")
        states = _fixed(sub.column("observation.state"), n, state_dim, "observation.state", dpath)
    else:
        states = np.zeros((n, 0), dtype=np.float32)
    if "timestamp" in sub.column_names:
        ts = sub.column("timestamp").to_numpy().astype(np.float64)
    else:
        ts = sub.column("frame_index").to_numpy() / fps
    # frames
    if cam.get("dtype") == "video":
        vchunk = row.get(f"videos/{camera_key}/chunk_index")
        vfile = row.get(f"videos/{camera_key}/file_index")
        from_ts = row.get(f"videos/{camera_key}/from_timestamp")
        if vchunk is None or vfile is None or from_ts is None:
            raise DataError(f"{root / 'meta' / 'episodes'}: episode {ei} has no videos/{camera_key}/"
                            "chunk_index, file_index or from_timestamp")
        vtemplate = info.get("video_path")
        if not vtemplate:
            raise DataError(f"{root / INFO_PATH} has a video feature but no video_path")
        vpath = _inside(root, vtemplate, video_key=camera_key, chunk_index=vchunk,
                        file_index=vfile, episode_index=ei)
        to_ts = row.get(f"videos/{camera_key}/to_timestamp")
        if to_ts is not None and float(from_ts) + float(ts[-1]) > float(to_ts) + tol:
            raise DataError(f"{root / 'meta' / 'episodes'}: episode {ei}'s frames run to "
                            f"{float(from_ts) + ts[-1]:.4f} s, past its to_timestamp {to_ts:.4f} s "
                            f"in {vpath}")
        frames = reader.frames(vpath, float(from_ts) + ts, tol)
    else:
        if camera_key not in sub.column_names:
            raise DataError(f"{dpath} lacks the image column {camera_key!r}")
        frames = _decode_images(sub.column(camera_key).to_pylist(), camera_key, dpath, size)
    want_hw = size or cam_hw
    if frames.shape[1:3] != tuple(want_hw):
        raise DataError(f"episode {ei}: decoded frames are {frames.shape[2]}x{frames.shape[1]}, "
                        f"info.json says {cam_hw[1]}x{cam_hw[0]} for {camera_key!r}")
    # last frame: its action is either our hold pad (tap.action_is_pad) or, in a foreign
    # dataset, an action with no next observation; both are dropped (N frames, N - 1 actions)
    actions = actions[:-1]
    # task / instruction
    task_index = int(sub.column("task_index")[0].as_py()) if "task_index" in sub.column_names \
        else None
    instruction = task_of.get(task_index) if task_index is not None else None
    if instruction is None:
        tasks = row.get("tasks") or []
        instruction = str(tasks[0]) if tasks else ""
    # success
    success = None
    for col in SUCCESS_COLUMNS:
        if row.get(col) is not None:
            success = bool(row[col])
            break
    if success is None and "next.success" in sub.column_names:
        success = bool(np.asarray(sub.column("next.success").to_numpy(zero_copy_only=False)).any())
    meta: dict[str, Any] = {}
    if row.get("tap.meta"):
        try:
            meta = dict(json.loads(row["tap.meta"]))
        except (json.JSONDecodeError, TypeError, ValueError) as err:
            raise DataError(f"{root / 'meta' / 'episodes'}: episode {ei}'s tap.meta is not "
                            f"JSON: {err}") from err
    if success is not None:
        meta["success"] = success
    columns = {c: row.get(c) for c in extra_cols if row.get(c) is not None}
    columns.update({c: row[c] for c in row if c.startswith("tap.") and c != "tap.meta"
                    and row[c] is not None})
    meta["lerobot"] = {"dataset": str(root), "episode_index": ei, "camera_key": camera_key,
                       "robot_type": info.get("robot_type"), "fps": info["fps"],
                       "columns": columns}
    src = source or row.get("tap.source") or ("expert" if instruction else "play")
    if src not in SOURCES:
        src = "expert" if instruction else "play"
    ep = Episode(frames=frames.astype(np.uint8), actions=actions, states=states, seg=None,
                 instruction=instruction, task=str(row.get("tap.task") or ""), source=src,
                 control_hz=fps, seed=int(row.get("tap.seed") or 0), meta=meta)
    return f"{name_prefix}-{ei:06d}", ep


__all__ = [
    "CODEBASE_VERSION", "DEFAULT_CAMERA_KEY", "available_video_codecs", "default_video_codec",
    "export_lerobot", "import_lerobot", "read_lerobot_info",
]


# ----------------------------------------------------------------------------- zip upload
ZIP_MAX_BYTES = 4 * 2**30  # what an uploaded dataset zip may unpack to
ZIP_MAX_MEMBERS = 100_000


def unpack_dataset_zip(data: bytes, dest: str | os.PathLike, name: str) -> Path:
    """An uploaded zip of one LeRobot v3.0 dataset, unpacked into `dest/<name>` (refused when
    that exists); returns the dataset folder (the one holding meta/info.json). Every member is
    checked before anything is written: no absolute path, no `..`, no link, at most
    ZIP_MAX_MEMBERS members and ZIP_MAX_BYTES unpacked, exactly one meta/info.json."""
    import io
    import stat
    import zipfile
    from pathlib import PurePosixPath

    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}", name):
        raise DataError(f"dataset name {name!r}: letters, digits, '_', '-' and '.' only")
    target = Path(dest) / name
    if target.exists():
        raise DataError(f"{target} exists already; remove it or upload under another name")
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        members = archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as err:
        raise DataError(f"{name}: not a readable zip ({err})") from err
    if len(members) > ZIP_MAX_MEMBERS:
        raise DataError(f"{name}: {len(members)} members, more than {ZIP_MAX_MEMBERS}")
    if sum(m.file_size for m in members) > ZIP_MAX_BYTES:
        raise DataError(f"{name}: unpacks to more than {ZIP_MAX_BYTES / 2**30:.0f} GiB")
    for m in members:
        path = PurePosixPath(m.filename)
        if path.is_absolute() or ".." in path.parts or "\\" in m.filename or ":" in m.filename:
            raise DataError(f"{name}: member {m.filename!r} leaves the dataset folder")
        if stat.S_ISLNK(m.external_attr >> 16):
            raise DataError(f"{name}: member {m.filename!r} is a link; links are not unpacked")
    infos = [PurePosixPath(m.filename) for m in members
             if PurePosixPath(m.filename).parts[-2:] == ("meta", "info.json")]
    if len(infos) != 1:
        raise DataError(f"{name}: holds {len(infos)} meta/info.json files; upload one LeRobot "
                        "v3.0 dataset per zip")
    try:
        target.mkdir(parents=True)
        archive.extractall(target)
    except OSError as err:
        shutil.rmtree(target, ignore_errors=True)
        raise DataError(f"{name}: cannot unpack into {target} ({err})") from err
    return target.joinpath(*infos[0].parts[:-2])
