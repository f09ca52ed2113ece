"""The LeRobot v3.0 layout (LeRobot 0.6 `codebase_version` "v3.0") and the checks an untrusted
info.json passes before any file it names is opened::

    meta/info.json                          fps, features, totals, path templates, splits
    meta/stats.json                         per feature: min / max / mean / std / count / q01..q99
    meta/tasks.parquet                      task string (index "task") -> task_index
    meta/episodes/chunk-000/file-000.parquet  one row per episode (ranges into data and videos)
    data/chunk-000/file-000.parquet         one row per frame
    videos/<camera key>/chunk-000/file-000.mp4  the episodes of a camera, one after the other
"""

from __future__ import annotations

import json
import re
import string
from pathlib import Path
from typing import Any

from tap_core.errors import DataError
from tap_core.jsontypes import is_int, is_number

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_META_DIR = "meta/episodes"  # the episode index: chunk-*/file-*.parquet
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
FPS_RANGE = (0.1, 1000.0)  # what an imported dataset's fps may be
TEMPLATE_FIELDS = ("chunk_index", "file_index", "episode_index", "episode_chunk", "video_key")
DEFAULT_CAMERA_KEY = "observation.images.image"
ACTION_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz", "gripper")
# LeRobot's own frame columns (lerobot.utils.constants.DEFAULT_FEATURES)
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
SUCCESS_COLUMNS = ("tap.success", "success", "is_success", "episode_success")


# ----- what an export writes ---------------------------------------------------------------------
def state_names(dim: int) -> list[str]:
    from tap_core.sim import STATE_DIM  # heavy: mujoco (tap_core.sim)

    if dim != STATE_DIM:
        return [f"state_{i}" for i in range(dim)]
    return ["ee_x", "ee_y", "ee_z", "ee_rx", "ee_ry", "ee_rz", "gripper_opening",
            "waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"]


def export_features(state_dim: int, frame_shape: tuple[int, ...], camera_key: str,
                    video_info: dict[str, Any]) -> dict[str, Any]:
    """info.json's features of an exported dataset: state, action, the tap flags, one camera."""
    return {
        "observation.state": {"dtype": "float32", "shape": [state_dim],
                              "names": state_names(state_dim)},
        "action": {"dtype": "float32", "shape": [7], "names": list(ACTION_NAMES)},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        "tap.action_is_pad": {"dtype": "bool", "shape": [1], "names": None},
        camera_key: {"dtype": "video", "shape": [int(frame_shape[0]), int(frame_shape[1]), 3],
                     "names": ["height", "width", "channels"], "info": video_info},
        **DEFAULT_FEATURES,
    }


def export_info(fps: int, features: dict[str, Any], episodes: int, frames: int, tasks: int,
                robot_type: str) -> dict[str, Any]:
    return {
        "codebase_version": CODEBASE_VERSION, "fps": fps, "features": features,
        "total_episodes": episodes, "total_frames": frames, "total_tasks": tasks,
        "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB, "data_path": DATA_PATH,
        "video_path": VIDEO_PATH, "robot_type": robot_type, "splits": {"train": f"0:{episodes}"},
    }


def write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=4) + "\n")


# ----- reading an untrusted info.json ------------------------------------------------------------
INFO_MAX_BYTES = 2**20  # a real info.json is a few kB


def load_info(root: Path) -> dict[str, Any]:
    """meta/info.json of the dataset at `root`, checked field by field (DataError naming it)."""
    path = root / INFO_PATH
    if path.is_symlink():
        raise DataError(f"{path} is a symbolic link; a dataset's info.json must be its own")
    if not root.is_dir():
        raise DataError(f"LeRobot dataset folder {root} does not exist")
    if not path.is_file():
        raise DataError(f"{path} is missing: {root} is not a LeRobot dataset")
    if path.stat().st_size > INFO_MAX_BYTES:
        raise DataError(f"{path} is larger than {INFO_MAX_BYTES // 2**20} MiB: not a dataset's "
                        "info.json")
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
    _check_fields(info, path)
    return info


def _check_fields(info: dict[str, Any], path: Path) -> None:
    if not isinstance(info["features"], dict):
        raise DataError(f"{path}: 'features' must be a mapping")
    fps = info["fps"]
    if not is_number(fps) or not FPS_RANGE[0] <= fps <= FPS_RANGE[1]:
        raise DataError(f"{path}: fps {fps!r} must be a number in [{FPS_RANGE[0]:g}, "
                        f"{FPS_RANGE[1]:g}]")
    _check_template(info["data_path"], "data_path", path)
    if info.get("video_path") is not None:
        _check_template(info["video_path"], "video_path", path)
    for key in ("total_episodes", "total_frames", "total_tasks"):
        value = info.get(key, 0)
        if not is_int(value) or not 0 <= value < 2**40:
            raise DataError(f"{path}: {key} {value!r:.40} must be a whole number >= 0")
    if not isinstance(info.get("robot_type") or "", str):
        raise DataError(f"{path}: robot_type must be text")
    for name, feat in info["features"].items():
        _check_feature(name, feat, path)


def _check_feature(name: str, feat: Any, where: Path) -> None:
    """A features entry: an object with a dtype name and a shape of whole numbers."""
    if not isinstance(feat, dict) or not isinstance(feat.get("dtype"), str):
        raise DataError(f"{where}: feature {name!r:.60} must be an object with a dtype name")
    shape = feat.get("shape", [])
    if not isinstance(shape, list) or len(shape) > 4 or any(
            not is_int(d) or not 0 <= d <= 65536 for d in shape):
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


def camera_keys(features: dict[str, Any]) -> list[str]:
    return [k for k, f in features.items()
            if isinstance(f, dict) and f.get("dtype") in ("video", "image")]


# ----- paths confined to the dataset -------------------------------------------------------------
def inside(root: Path, template: str, **fields: Any) -> Path:
    """The dataset file a checked template names, confined to `root`: no absolute path, no
    `..`, no symlink leading out. Which outside paths exist is never told."""
    rel = Path(template.format(**{k: (v if k == "video_key" else int(v))
                                  for k, v in fields.items()}))
    if rel.is_absolute() or ".." in rel.parts:
        raise DataError(f"{root / INFO_PATH}: a path template names {str(rel)[:120]!r}, which "
                        "lies outside the dataset folder; refused")
    return confined(root, root / rel)


def confined(root: Path, path: Path) -> Path:
    """`path` resolved, if it stays inside the dataset `root` (a symlink may not lead out)."""
    full = path.resolve()
    if not full.is_relative_to(root.resolve()):
        raise DataError(f"{path} leads outside the dataset folder {root}; refused")
    return full
