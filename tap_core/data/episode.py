"""The episode format on disk.

An episode is a folder `<root>/episodes/<name>/` holding one `.npy` array per
field (memory-mapped on read, so a DataLoader streams datasets larger than
memory) and `meta.json`. Writing is atomic per episode: arrays go to a hidden
temporary folder that is renamed into place only when complete, so a crash
mid-write leaves no half episode visible.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tap_core.errors import DataError

SOURCES = ("play", "expert", "other_task", "rollout")  # rollout: a policy's, replayed
ARRAYS = ("frames", "actions", "states", "seg")
EPISODES_DIR = "episodes"
FORMAT_VERSION = 1


@dataclass
class Episode:
    """One trajectory (o_0, a_0, o_1, ..., o_T) with its metadata."""

    frames: np.ndarray  # (T+1, H, W, 3) uint8 observations
    actions: np.ndarray  # (T, 7) float32 delta-EE actions, environment units
    states: np.ndarray  # (T+1, S) float32 proprio state (EE pose, gripper, joints)
    seg: np.ndarray | None = None  # (T+1, H, W) uint8 category ids, optional
    instruction: str = ""  # empty for task-agnostic data
    task: str = ""  # task name, or "" for random play
    source: str = "play"  # one of SOURCES
    control_hz: float = 5.0  # rate of the actions
    seed: int = 0  # seed the episode was generated with
    meta: dict[str, Any] = field(default_factory=dict)  # anything else (JSON-serialisable)

    def __post_init__(self) -> None:
        self.frames = np.asarray(self.frames)
        self.actions = np.asarray(self.actions, dtype=np.float32)
        self.states = np.asarray(self.states, dtype=np.float32)
        if self.frames.ndim != 4 or self.frames.shape[-1] != 3 or self.frames.dtype != np.uint8:
            raise DataError(
                f"frames must be (T+1, H, W, 3) uint8, got {self.frames.shape} {self.frames.dtype}"
            )
        t = len(self.actions)
        if self.actions.ndim != 2 or self.actions.shape[1] != 7:
            raise DataError(f"actions must be (T, 7), got {self.actions.shape}")
        if len(self.frames) != t + 1:
            raise DataError(f"{len(self.frames)} frames for {t} actions: expected T+1 = {t + 1}")
        if len(self.states) != t + 1:
            raise DataError(f"{len(self.states)} states for {t} actions: expected T+1 = {t + 1}")
        if self.seg is not None:
            self.seg = np.asarray(self.seg, dtype=np.uint8)
            if self.seg.shape != self.frames.shape[:3]:
                raise DataError(f"seg shape {self.seg.shape} != frames {self.frames.shape[:3]}")
        if self.source not in SOURCES:
            raise DataError(f"source {self.source!r} is not one of {SOURCES}")
        if not np.isfinite(self.actions).all():
            raise DataError("actions contain NaN or inf")
        if self.control_hz <= 0:
            raise DataError(f"control_hz must be > 0, got {self.control_hz}")

    @property
    def num_steps(self) -> int:
        return len(self.actions)

    def metadata(self) -> dict[str, Any]:
        """JSON-serialisable metadata (everything but the arrays)."""
        out = {k: v for k, v in asdict(self).items() if k not in ARRAYS}
        out.update(
            format_version=FORMAT_VERSION,
            num_steps=self.num_steps,
            image_shape=list(self.frames.shape[1:]),
            has_seg=self.seg is not None,
        )
        return out


def write_episode(root: str | os.PathLike, episode: Episode, name: str | None = None) -> Path:
    """Write `episode` under `root/episodes/<name>` atomically; returns its folder.

    An existing episode of the same name is never overwritten (DataError)."""
    base = Path(root) / EPISODES_DIR
    base.mkdir(parents=True, exist_ok=True)
    name = name or f"ep-{uuid.uuid4().hex[:12]}"
    final = base / name
    if final.exists():
        raise DataError(f"episode {final} already exists; refusing to overwrite it")
    tmp = base / f".tmp-{name}-{uuid.uuid4().hex[:6]}"
    tmp.mkdir()
    try:
        for key in ARRAYS:
            value = getattr(episode, key)
            if value is not None:
                np.save(tmp / f"{key}.npy", value)
        (tmp / "meta.json").write_text(json.dumps(episode.metadata(), indent=1))
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def read_episode(path: str | os.PathLike, mmap: bool = True) -> Episode:
    """Read an episode folder (arrays memory-mapped unless mmap=False)."""
    path = Path(path)
    meta_path = path / "meta.json"
    if not meta_path.is_file():
        raise DataError(f"{path} is not an episode folder (no meta.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"{meta_path} is not valid JSON: {err}") from err
    mode = "r" if mmap else None
    arrays = {}
    for key in ARRAYS:
        file = path / f"{key}.npy"
        if file.is_file():
            try:
                arrays[key] = np.load(file, mmap_mode=mode, allow_pickle=False)
            except ValueError as err:
                raise DataError(f"{file} is not a readable .npy array: {err}") from err
        elif key != "seg":
            raise DataError(f"episode {path} lacks {key}.npy")
    fields = {k: meta[k] for k in ("instruction", "task", "source", "control_hz", "seed", "meta")}
    return Episode(**arrays, **fields)


def read_meta(path: str | os.PathLike) -> dict[str, Any]:
    """Only the metadata of an episode folder (cheap)."""
    return json.loads((Path(path) / "meta.json").read_text())


def list_episodes(root: str | os.PathLike) -> list[Path]:
    """Episode folders under `root` (sorted by name); hidden temporaries are ignored.

    `root` may be a dataset root (holding `episodes/`) or a folder of datasets:
    every `episodes/` folder below it counts."""
    root = Path(root)
    if not root.exists():
        raise DataError(f"dataset folder {root} does not exist")
    bases = [root / EPISODES_DIR] if (root / EPISODES_DIR).is_dir() else sorted(
        p for p in root.rglob(EPISODES_DIR) if p.is_dir()
    )
    found = [
        ep for base in bases for ep in sorted(base.iterdir())
        if ep.is_dir() and not ep.name.startswith(".") and (ep / "meta.json").is_file()
    ]
    return found


def episode_exists(root: str | os.PathLike, name: str) -> bool:
    """True when a complete episode `name` is on disk (used to resume collection)."""
    return (Path(root) / EPISODES_DIR / name / "meta.json").is_file()
