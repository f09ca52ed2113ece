"""A LeRobot v3.0 dataset read into workbench episodes, and summarised for a page.

The task string becomes the instruction. `source` is "expert" for an instructed episode and
"play" for one with an empty task string (an exported workbench episode keeps its own source
through the `tap.source` column). `meta["success"]` comes from an episode-level `tap.success` /
`success` / `is_success` column, else from a `next.success` frame column (True at any frame:
LeRobot's evaluation counts an episode as a success once it succeeded), and is absent when the
dataset says nothing: such an episode is neither a success nor a failure. Frames come from a
video feature (see `video`) or from an `image` feature (PNG/JPEG bytes in the data parquet).
"""

from __future__ import annotations

import functools
import io
import json
import os
import shutil
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from PIL import Image

from tap_core.data.episode import EPISODES_DIR, SOURCES, Episode, write_episode
from tap_core.data.lerobot import tables
from tap_core.data.lerobot.format import (
    DEFAULT_CAMERA_KEY,
    EPISODES_META_DIR,
    INFO_PATH,
    SUCCESS_COLUMNS,
    TASKS_PATH,
    camera_keys,
    confined,
    inside,
    load_info,
)
from tap_core.data.lerobot.tables import ArrowException
from tap_core.data.lerobot.video import VideoReader
from tap_core.errors import ConfigError, DataError, TapError

if TYPE_CHECKING:
    from tap_core.data.lerobot.tables import DataFiles

STAGING = ".import-"  # + pid-random: the staging folder of an import under way
MAX_FRAME_SIDE = 4096  # pixels: a camera frame larger than this is refused before decoding
# episode-index columns of the format itself; the others travel into meta["lerobot"]["columns"]
STANDARD_EPISODE_COLUMNS = {
    "episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index",
    "data/chunk_index", "data/file_index", "meta/episodes/chunk_index",
    "meta/episodes/file_index"}


def _named_errors(fn):
    """A dataset is data: whatever a malformed one makes a library raise becomes a DataError
    naming the dataset (the project's own errors pass through)."""

    @functools.wraps(fn)
    def wrapped(path, *args, **kwargs):

        try:
            return fn(path, *args, **kwargs)
        except TapError:
            raise
        except (ValueError, TypeError, KeyError, IndexError, AttributeError, OverflowError,
                RecursionError, OSError, UnicodeError, NotImplementedError,
                ArrowException) as err:
            raise DataError(f"{path} is not a readable LeRobot v3.0 dataset: "
                            f"{type(err).__name__}: {str(err)[:200]}") from err

    return wrapped


# ----- summary -----------------------------------------------------------------------------------
@_named_errors
def read_lerobot_info(path: str | os.PathLike) -> dict[str, Any]:
    """A summary of a LeRobot v3.0 dataset for a page: episodes, frames, fps, cameras,
    features (name -> dtype and shape), tasks, robot type and video codecs."""

    root = Path(path)
    info = load_info(root)
    feats = info["features"]
    cameras = camera_keys(feats)
    tasks_path = confined(root, root / TASKS_PATH)
    tasks = tables.task_names(tasks_path) if tasks_path.is_file() else []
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


# ----- import ------------------------------------------------------------------------------------
class ImportPlan(NamedTuple):
    """What every episode of one import is read with."""

    root: Path  # the dataset
    info: dict[str, Any]  # its checked info.json
    camera_key: str
    camera: dict[str, Any]  # the camera's feature
    camera_hw: tuple[int, int]  # its (height, width) by info.json
    state_dim: int | None  # None: the dataset has no observation.state
    task_of: dict[int, str]  # task_index -> task string
    tolerance: float  # seconds a decoded frame may be off its timestamp
    size: tuple[int, int] | None  # resize frames to (h, w)
    source: str | None  # forced source
    extra_columns: list[str]  # foreign episode-index columns kept in meta

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    @property
    def index_dir(self) -> Path:
        return self.root / EPISODES_META_DIR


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

    root = Path(path)
    info = load_info(root)
    size = _as_size(image_size)
    if source is not None and source not in SOURCES:
        raise ConfigError(f"source={source!r} must be one of {SOURCES}")
    tol = 0.4 / float(info["fps"]) if tolerance_s is None else float(tolerance_s)
    camera_key = _pick_camera(root, info["features"], camera_key)
    _check_action(root, info["features"])
    state_dim = _state_dim(root, info["features"])
    camera_hw = _camera_hw(root, camera_key, info["features"][camera_key])
    task_of: dict[int, str] = {}
    tasks_path = confined(root, root / TASKS_PATH)
    if int(info.get("total_tasks", 1)) > 0 or tasks_path.exists():
        task_of = tables.task_index(tasks_path)
    index = tables.episodes_table(root)
    rows = _selected_rows(root, index.to_pylist(), episodes)
    extra_columns = [c for c in index.column_names if c not in STANDARD_EPISODE_COLUMNS
                     and not c.startswith(("stats/", "videos/", "tap."))]
    plan = ImportPlan(root, info, camera_key, info["features"][camera_key], camera_hw,
                      state_dim, task_of, tol, size, source, extra_columns)
    names = _free_names(rows, Path(out_root) / EPISODES_DIR, name_prefix)
    return _write_all(plan, rows, names, Path(out_root), tables.DataFiles())


def _pick_camera(root: Path, feats: dict[str, Any], camera_key: str | None) -> str:
    """The camera to read: by default observation.images.image, else the first one."""
    cameras = camera_keys(feats)
    if camera_key is None:
        if not cameras:
            raise DataError(f"{root / INFO_PATH} declares no video or image feature")
        camera_key = DEFAULT_CAMERA_KEY if DEFAULT_CAMERA_KEY in cameras else cameras[0]
    elif camera_key not in cameras:
        raise DataError(f"{root / INFO_PATH}: camera {camera_key!r} is not a feature; "
                        f"cameras: {cameras}")
    return camera_key


def _check_action(root: Path, feats: dict[str, Any]) -> None:
    if "action" not in feats:
        raise DataError(f"{root / INFO_PATH} declares no 'action' feature")
    act_shape = list(feats["action"].get("shape") or [])
    if act_shape != [7]:
        raise DataError(f"{root / INFO_PATH}: action shape {act_shape} is not [7]: the workbench "
                        "takes 7-D delta-EE actions (dx, dy, dz, axis-angle, gripper)")


def _state_dim(root: Path, feats: dict[str, Any]) -> int | None:
    if "observation.state" not in feats:
        return None
    shp = list(feats["observation.state"].get("shape") or [])
    if len(shp) != 1:
        raise DataError(f"{root / INFO_PATH}: observation.state shape {shp} is not 1-D")
    return int(shp[0])


def _camera_hw(root: Path, camera_key: str, cam: dict[str, Any]) -> tuple[int, int]:
    """(height, width) of a camera feature, in (H, W, C) or (C, H, W) layout, each side at
    most MAX_FRAME_SIDE pixels (frames are checked against it before they are decoded)."""
    cam_shape = list(cam.get("shape") or [])
    if len(cam_shape) != 3:
        raise DataError(f"{root / INFO_PATH}: camera {camera_key!r} shape {cam_shape} is not 3-D")
    names = cam.get("names") or ["height", "width", "channels"]
    hw = (int(cam_shape[1]), int(cam_shape[2])) if list(names)[:1] == ["channels"] \
        else (int(cam_shape[0]), int(cam_shape[1]))
    if not all(0 < side <= MAX_FRAME_SIDE for side in hw):
        raise DataError(f"{root / INFO_PATH}: camera {camera_key!r} is {hw[1]}x{hw[0]}; the "
                        f"workbench reads frames of 1 to {MAX_FRAME_SIDE} pixels a side")
    return hw


def _selected_rows(root: Path, rows: list[dict[str, Any]],
                   episodes: Iterable[int] | None) -> list[dict[str, Any]]:
    """The episode-index rows to import, by episode_index; each episode listed once."""
    rows.sort(key=lambda r: r["episode_index"])
    if episodes is not None:
        wanted = {int(e) for e in episodes}
        missing = wanted - {int(r["episode_index"]) for r in rows}
        if missing:
            raise DataError(f"{root}: episodes {sorted(missing)} are not in the dataset")
        rows = [r for r in rows if int(r["episode_index"]) in wanted]
    indices = [int(r["episode_index"]) for r in rows]
    dupes = sorted({i for i in indices if indices.count(i) > 1}) if len(set(indices)) < len(
        indices) else []
    if dupes:
        raise DataError(f"{root / EPISODES_META_DIR} lists episodes {dupes[:10]} more than "
                        "once; nothing was imported")
    return rows


def _free_names(rows: list[dict[str, Any]], episodes_dir: Path, prefix: str) -> list[str]:
    """The episode names of `rows`, none of them taken under `episodes_dir`."""
    names = [f"{prefix}-{int(r['episode_index']):06d}" for r in rows]
    taken = [n for n in names if (episodes_dir / n).exists()]
    if taken:
        more = f" and {len(taken) - 3} more" if len(taken) > 3 else ""
        raise DataError(f"{len(taken)} of its episodes ({', '.join(taken[:3])}{more}) were "
                        f"imported into {episodes_dir.parent.name}/{episodes_dir.name} already; "
                        "nothing was imported (remove them or use another name prefix)")
    return names


def _write_all(plan: ImportPlan, rows: list[dict[str, Any]], names: list[str], out_root: Path,
               data_files: DataFiles) -> list[Path]:
    """Every episode converted into a staging folder (one in memory at a time), then renamed
    into place: a failed import leaves nothing behind."""
    _remove_abandoned_staging(out_root)
    staging = out_root / f"{STAGING}{os.getpid()}-{uuid.uuid4().hex[:8]}"
    reader = VideoReader(plan.size)
    try:
        for row, name in zip(rows, names, strict=True):
            ep = _read_episode(plan, row, data_files, reader)
            write_episode(staging, ep, name=name)
            del ep
        final = out_root / EPISODES_DIR
        final.mkdir(parents=True, exist_ok=True)
        out = []
        for name in names:
            os.rename(staging / EPISODES_DIR / name, final / name)
            out.append(final / name)
        return out
    finally:
        reader.close()
        shutil.rmtree(staging, ignore_errors=True)


def _remove_abandoned_staging(out_root: Path) -> None:
    """Staging folders of imports whose process is gone (killed mid-import): never listed as
    episodes (list_episodes skips hidden folders), and removed here."""
    for old in out_root.glob(f"{STAGING}*") if out_root.is_dir() else []:
        pid = old.name[len(STAGING):].partition("-")[0]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(old, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


# ----- one episode -------------------------------------------------------------------------------
def _read_episode(plan: ImportPlan, row: dict[str, Any], data_files: DataFiles,
                  reader: VideoReader) -> Episode:
    dpath, sub = _episode_rows(plan, row, data_files)
    n = sub.num_rows
    actions = _fixed(sub.column("action"), n, 7, "action", dpath)
    if plan.state_dim is not None:
        if "observation.state" not in sub.column_names:
            raise DataError(f"{dpath} lacks the column 'observation.state'")
        states = _fixed(sub.column("observation.state"), n, plan.state_dim, "observation.state",
                        dpath)
    else:
        states = np.zeros((n, 0), dtype=np.float32)
    if "timestamp" in sub.column_names:
        ts = sub.column("timestamp").to_numpy().astype(np.float64)
    else:
        ts = sub.column("frame_index").to_numpy() / plan.fps
    frames = _frames(plan, row, sub, ts, dpath, reader)
    # the last frame's action is our hold pad or, in a foreign dataset, has no next
    # observation: dropped either way (N frames, N - 1 actions)
    actions = actions[:-1]
    instruction = _instruction(plan, row, sub)
    meta = _meta(plan, row, _success(row, sub))
    src = plan.source or row.get("tap.source") or ("expert" if instruction else "play")
    if src not in SOURCES:
        src = "expert" if instruction else "play"
    return Episode(frames=frames.astype(np.uint8), actions=actions, states=states, seg=None,
                   instruction=instruction, task=str(row.get("tap.task") or ""), source=src,
                   control_hz=plan.fps, seed=int(row.get("tap.seed") or 0), meta=meta)


def _episode_rows(plan: ImportPlan, row: dict[str, Any], data_files: DataFiles):
    """The data file of the episode `row` and its frames there, checked against the row."""
    ei = int(row["episode_index"])
    chunk = int(row.get("data/chunk_index") or 0)
    file = int(row.get("data/file_index") or 0)
    dpath = inside(plan.root, plan.info["data_path"], chunk_index=chunk, file_index=file,
                   episode_index=ei, episode_chunk=chunk)
    sub = data_files.episode(dpath, ei)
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
    return dpath, sub


def _frames(plan: ImportPlan, row: dict[str, Any], sub, ts: np.ndarray, dpath: Path,
            reader: VideoReader) -> np.ndarray:
    """The episode's camera frames at timestamps `ts`, from its video or its image column."""
    ei, camera_key = int(row["episode_index"]), plan.camera_key
    if plan.camera.get("dtype") == "video":
        vpath, from_ts = _video_range(plan, row, ts)
        frames = reader.frames(vpath, from_ts + ts, plan.tolerance)
    else:
        if camera_key not in sub.column_names:
            raise DataError(f"{dpath} lacks the image column {camera_key!r}")
        frames = _decode_images(sub.column(camera_key).to_pylist(), camera_key, dpath, plan.size,
                                plan.camera_hw)
    want_hw = plan.size or plan.camera_hw
    if frames.shape[1:3] != tuple(want_hw):
        cam_hw = plan.camera_hw
        raise DataError(f"episode {ei}: decoded frames are {frames.shape[2]}x{frames.shape[1]}, "
                        f"info.json says {cam_hw[1]}x{cam_hw[0]} for {camera_key!r}")
    return frames


def _video_range(plan: ImportPlan, row: dict[str, Any], ts: np.ndarray) -> tuple[Path, float]:
    """The video file of the episode `row` and where in it the episode starts (seconds)."""
    ei, key = int(row["episode_index"]), plan.camera_key
    vchunk = row.get(f"videos/{key}/chunk_index")
    vfile = row.get(f"videos/{key}/file_index")
    from_ts = row.get(f"videos/{key}/from_timestamp")
    if vchunk is None or vfile is None or from_ts is None:
        raise DataError(f"{plan.index_dir}: episode {ei} has no videos/{key}/"
                        "chunk_index, file_index or from_timestamp")
    vtemplate = plan.info.get("video_path")
    if not vtemplate:
        raise DataError(f"{plan.root / INFO_PATH} has a video feature but no video_path")
    vpath = inside(plan.root, vtemplate, video_key=key, chunk_index=vchunk, file_index=vfile,
                   episode_index=ei)
    to_ts = row.get(f"videos/{key}/to_timestamp")
    if to_ts is not None and float(from_ts) + float(ts[-1]) > float(to_ts) + plan.tolerance:
        raise DataError(f"{plan.index_dir}: episode {ei}'s frames run to "
                        f"{float(from_ts) + ts[-1]:.4f} s, past its to_timestamp {to_ts:.4f} s "
                        f"in {vpath}")
    return vpath, float(from_ts)


def _instruction(plan: ImportPlan, row: dict[str, Any], sub) -> str:
    """The task string of the episode's task_index, else the first of its `tasks`."""
    task_index = int(sub.column("task_index")[0].as_py()) if "task_index" in sub.column_names \
        else None
    instruction = plan.task_of.get(task_index) if task_index is not None else None
    if instruction is None:
        tasks = row.get("tasks") or []
        instruction = str(tasks[0]) if tasks else ""
    return instruction


def _success(row: dict[str, Any], sub) -> bool | None:
    for col in SUCCESS_COLUMNS:
        if row.get(col) is not None:
            return bool(row[col])
    if "next.success" in sub.column_names:
        return bool(np.asarray(sub.column("next.success").to_numpy(zero_copy_only=False)).any())
    return None


def _meta(plan: ImportPlan, row: dict[str, Any], success: bool | None) -> dict[str, Any]:
    """The episode's meta: its exported `tap.meta`, its success and where it came from."""
    ei = int(row["episode_index"])
    meta: dict[str, Any] = {}
    if row.get("tap.meta"):
        try:
            meta = dict(json.loads(row["tap.meta"]))
        except (json.JSONDecodeError, TypeError, ValueError) as err:
            raise DataError(f"{plan.index_dir}: episode {ei}'s tap.meta is not "
                            f"JSON: {err}") from err
    if success is not None:
        meta["success"] = success
    columns = {c: row.get(c) for c in plan.extra_columns if row.get(c) is not None}
    columns.update({c: row[c] for c in row if c.startswith("tap.") and c != "tap.meta"
                    and row[c] is not None})
    meta["lerobot"] = {"dataset": str(plan.root), "episode_index": ei,
                       "camera_key": plan.camera_key, "robot_type": plan.info.get("robot_type"),
                       "fps": plan.info["fps"], "columns": columns}
    return meta


# ----- column decoding ---------------------------------------------------------------------------
def _decode_images(values: list, key: str, path: Path, size, camera_hw: tuple[int, int]
                   ) -> np.ndarray:
    """Embedded PNG / JPEG frames; each one's size (read from its header) must be info.json's
    before its pixels are decoded."""
    out = []
    for i, v in enumerate(values):
        data = v.get("bytes") if isinstance(v, dict) else v
        if data is None:
            raise DataError(f"{path}: image feature {key!r} holds no embedded bytes")
        try:
            img = Image.open(io.BytesIO(data))
            if img.size != (camera_hw[1], camera_hw[0]):
                raise DataError(f"{path}: frame {i} of {key!r} is {img.size[0]}x{img.size[1]}, "
                                f"info.json says {camera_hw[1]}x{camera_hw[0]}; nothing was "
                                "decoded")
            img = img.convert("RGB")
        except (OSError, Image.DecompressionBombError, SyntaxError) as err:
            raise DataError(f"{path}: frame {i} of {key!r} is not a readable image: "
                            f"{type(err).__name__}: {str(err)[:120]}") from err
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
