"""The episode format on disk.

An episode is a folder `<root>/episodes/<name>/` holding one array file per
field and `meta.json`. Since format version 2, frames and segmentation are
zstd-compressed in chunks of frames (`frames.zst`, `seg.zst`, see the frame store
below; 16x smaller than .npy) and decoded lazily on access; actions and states
stay `.npy`. Version 1 episodes (every field `.npy`, memory-mapped on read) read
unchanged. Either way a DataLoader streams datasets larger than memory. Writing
is atomic per episode: arrays go to a hidden temporary folder that is renamed
into place only when complete, so a crash mid-write leaves no half episode
visible.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import threading
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from tap_core.constants import CONTROL_HZ
from tap_core.errors import DataError

SOURCES = ("play", "expert", "other_task", "rollout")  # rollout: a policy's, replayed
ARRAYS = ("frames", "actions", "states", "seg")
EPISODES_DIR = "episodes"
FORMAT_VERSION = 2  # 1: every array .npy; 2: frames and seg as .zst

# ----------------------------------------------------------------------------- frame store
# Frames and segmentation dominate an episode and are stored compressed with zstd (via
# pyarrow): lossless, so training on a compressed episode is training on the .npy one, and it
# decodes far faster than video; chunks of CHUNK_FRAMES give random access to one frame.
# Actions and states stay .npy. The candidates' sizes: docs/benchmarks.md, "Episodes on disk".
STORE_MAGIC = b"TAPZSTD1"  # first bytes of a .zst array file
STORE_SUFFIX = ".zst"
COMPRESSED = ("frames", "seg")  # the arrays `write_episode(storage="zstd")` compresses
STORAGES = ("zstd", "npy")  # what write_episode accepts; zstd is the default
CHUNK_FRAMES = 8  # frames per independently decodable zstd chunk
ZSTD_LEVEL = 9  # zstd level: encoding stays cheap beside simulating the episode


class ChunkCache:
    """A thread-safe LRU of decoded chunks, bounded in bytes, shared by many arrays.

    A dataset larger than memory keeps only the recently used chunks decoded."""

    def __init__(self, max_bytes: int = 256 * 2**20):
        if max_bytes < 0:
            raise DataError(f"ChunkCache max_bytes must be >= 0, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self.nbytes = 0
        self.hits = self.misses = 0
        self._items: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple, load) -> np.ndarray:
        """The cached value of `key`, or `load()` (then cached, evicting the oldest)."""
        with self._lock:
            if key in self._items:
                self.hits += 1
                self._items.move_to_end(key)
                return self._items[key]
        value = load()
        with self._lock:
            self.misses += 1
            if key not in self._items and value.nbytes <= self.max_bytes:
                self._items[key] = value
                self.nbytes += value.nbytes
            while self.nbytes > self.max_bytes:
                self.nbytes -= self._items.popitem(last=False)[1].nbytes
        return value


DEFAULT_CACHE = ChunkCache()  # used by read_episode when no cache is given


def write_compressed(path: Path, array: np.ndarray) -> None:
    """Write a uint8 array (N, ...) as a header (JSON: shape, chunk, offsets) and zstd chunks."""
    array = np.ascontiguousarray(array, dtype=np.uint8)
    codec = pa.Codec("zstd", ZSTD_LEVEL)
    chunks = [codec.compress(array[i : i + CHUNK_FRAMES].tobytes(), asbytes=True)
              for i in range(0, len(array), CHUNK_FRAMES)]
    offsets = np.concatenate([[0], np.cumsum([len(c) for c in chunks])]).tolist()
    header = json.dumps({"shape": list(array.shape), "dtype": "uint8", "codec": "zstd",
                         "chunk": CHUNK_FRAMES, "offsets": offsets}).encode()
    with open(path, "wb") as f:
        f.write(STORE_MAGIC + len(header).to_bytes(4, "little") + header)
        f.writelines(chunks)


class CompressedArray:
    """A read-only uint8 array (N, ...) in a .zst file, decoded chunk by chunk on access.

    It indexes like the memory-mapped .npy it replaces (`a[t]`, `a[t : t + 2]`, `a[idx]`,
    `np.asarray(a)`, `len`, `shape`), so callers of `Episode.frames` need no change;
    returned arrays are read-only, like a mode "r" memmap."""

    def __init__(self, path: str | os.PathLike, cache: ChunkCache | None = None):
        self.path = Path(path)
        try:
            with open(self.path, "rb") as f:
                magic, size = f.read(len(STORE_MAGIC)), int.from_bytes(f.read(4), "little")
                if magic != STORE_MAGIC:
                    raise ValueError(f"starts with {magic!r}, not {STORE_MAGIC!r}")
                header = json.loads(f.read(size))
            self.shape = tuple(int(s) for s in header["shape"])
            self._chunk = int(header["chunk"])
            self._offsets = [int(o) for o in header["offsets"]]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise DataError(f"{self.path} is not a readable {STORE_SUFFIX} array: {err}") from err
        self._data_start = len(STORE_MAGIC) + 4 + size
        self._cache = cache if cache is not None else DEFAULT_CACHE
        self.dtype, self.ndim = np.dtype(np.uint8), len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def _decode(self, c: int) -> np.ndarray:
        start, stop = self._offsets[c], self._offsets[c + 1]
        with open(self.path, "rb") as f:
            f.seek(self._data_start + start)
            blob = f.read(stop - start)
        rows = min(self._chunk, self.shape[0] - c * self._chunk)
        size = rows * int(np.prod(self.shape[1:]))
        try:
            raw = pa.Codec("zstd").decompress(blob, decompressed_size=size, asbytes=True)
        except (OSError, ValueError) as err:
            raise DataError(f"{self.path}: chunk {c} does not decode: {err}") from err
        out = np.frombuffer(raw, dtype=np.uint8).reshape(rows, *self.shape[1:])
        out.flags.writeable = False  # shared through the cache
        return out

    def chunk(self, c: int) -> np.ndarray:
        """Rows [c * chunk, (c + 1) * chunk) decoded (from the cache when there)."""
        return self._cache.get((str(self.path), c), lambda: self._decode(c))

    def __getitem__(self, key):
        first, rest = (key[0], key[1:]) if isinstance(key, tuple) else (key, ())
        if isinstance(first, (int, np.integer)):
            t = int(first) + (self.shape[0] if first < 0 else 0)
            if not 0 <= t < self.shape[0]:
                raise IndexError(f"index {first} out of range for {self.shape[0]} rows")
            return self.chunk(t // self._chunk)[t % self._chunk][rest]
        rows = np.arange(self.shape[0])[first]
        out = np.empty((len(rows), *self.shape[1:]), dtype=np.uint8)
        for c in np.unique(rows // self._chunk):
            hit = rows // self._chunk == c
            out[hit] = self.chunk(int(c))[rows[hit] % self._chunk]
        return out[(slice(None), *rest)] if rest else out

    def __array__(self, dtype=None, copy=None):
        out = self[:]
        return out if dtype is None else out.astype(dtype)

    def __getattr__(self, name: str):
        """Any other ndarray attribute (astype, mean, nbytes, ...) of the decoded array, so
        code written for the .npy memmap keeps working (it decodes the whole array)."""
        if name.startswith("_") or not hasattr(np.ndarray, name):
            raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")
        return getattr(self[:], name)

    def __repr__(self) -> str:
        return f"CompressedArray({self.path}, shape={self.shape})"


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
    control_hz: float = CONTROL_HZ  # rate of the actions
    seed: int = 0  # seed the episode was generated with
    meta: dict[str, Any] = field(default_factory=dict)  # anything else (JSON-serialisable)

    def __post_init__(self) -> None:
        if not isinstance(self.frames, CompressedArray):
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
            if not isinstance(self.seg, CompressedArray):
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

    def metadata(self, storage: str = "npy") -> dict[str, Any]:
        """JSON-serialisable metadata (everything but the arrays), as written with `storage`."""
        out = {f.name: copy.deepcopy(getattr(self, f.name)) for f in fields(self)
               if f.name not in ARRAYS}
        out.update(
            format_version=1 if storage == "npy" else FORMAT_VERSION,
            storage=storage,
            num_steps=self.num_steps,
            image_shape=list(self.frames.shape[1:]),
            has_seg=self.seg is not None,
        )
        return out


def write_episode(root: str | os.PathLike, episode: Episode, name: str | None = None,
                  storage: str = "zstd") -> Path:
    """Write `episode` under `root/episodes/<name>` atomically; returns its folder.

    `storage` "zstd" (the default) compresses frames and seg losslessly (see the frame
    store above); "npy" writes the version 1 layout. An existing episode of the same name is
    never overwritten (DataError)."""
    if storage not in STORAGES:
        raise DataError(f"storage must be one of {STORAGES}, got {storage!r}")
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
            if value is None:
                continue
            if storage == "zstd" and key in COMPRESSED:
                write_compressed(tmp / f"{key}{STORE_SUFFIX}", np.asarray(value))
            else:
                np.save(tmp / f"{key}.npy", np.asarray(value))
        (tmp / "meta.json").write_text(json.dumps(episode.metadata(storage), indent=1))
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def read_episode(path: str | os.PathLike, mmap: bool = True,
                 cache: ChunkCache | None = None) -> Episode:
    """Read an episode folder of either format version.

    With mmap (the default) .npy arrays are memory-mapped and .zst arrays decode lazily,
    chunk by chunk, through `cache` (DEFAULT_CACHE when None); mmap=False loads every array
    into memory now."""
    path = Path(path)
    meta_path = path / "meta.json"
    if not meta_path.is_file():
        raise DataError(f"{path} is not an episode folder (no meta.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"{meta_path} is not valid JSON: {err}") from err
    arrays = {}
    for key in ARRAYS:
        value = _read_array(path, key, mmap, cache)
        if value is not None:
            arrays[key] = value
        elif key != "seg":
            raise DataError(f"episode {path} lacks {key}.npy (or {key}{STORE_SUFFIX})")
    missing = [k for k in ("instruction", "task", "source", "control_hz", "seed", "meta")
               if k not in meta]
    if missing:
        raise DataError(f"{meta_path} lacks the field(s) {missing}")
    fields_ = {k: meta[k] for k in ("instruction", "task", "source", "control_hz", "seed", "meta")}
    return Episode(**arrays, **fields_)


def _read_array(path: Path, key: str, mmap: bool, cache: ChunkCache | None):
    """The array `key` of an episode folder (.zst before .npy), or None when neither exists."""
    packed = path / f"{key}{STORE_SUFFIX}"
    if packed.is_file():
        array = CompressedArray(packed, cache)
        return array if mmap else np.array(array)
    file = path / f"{key}.npy"
    if not file.is_file():
        return None
    try:
        return np.load(file, mmap_mode="r" if mmap else None, allow_pickle=False)
    except ValueError as err:
        raise DataError(f"{file} is not a readable .npy array: {err}") from err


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
        and not any(part.startswith(".") for part in p.relative_to(root).parts)
    )
    found = [
        ep for base in bases for ep in sorted(base.iterdir())
        if ep.is_dir() and not ep.name.startswith(".") and (ep / "meta.json").is_file()
    ]
    return found


def episode_exists(root: str | os.PathLike, name: str) -> bool:
    """True when a complete episode `name` is on disk (used to resume collection)."""
    return (Path(root) / EPISODES_DIR / name / "meta.json").is_file()
