"""The frames a dictionary is learned on and described by: stored evaluation episodes (the
expert's, TAP's and BC's rollouts) restored and rendered at the policy camera by the replay,
with each step's simulator state (end-effector position, gripper opening, the target's
position) beside the frame. The same frames serve every model, so dictionaries of two models
are compared on one set of inputs. Cached per episode as `<cache>/<uid>.npz`."""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from tap_core.errors import AnalysisError
from tap_core.evaluation.replay import ReplayConfig, replay_source, simulate
from tap_core.evaluation.replay.config import NotReplayable, ReplayError
from tap_core.failures.queue import url_roots
from tap_core.store import LabelStore

REPLAY = ReplayConfig(size=128, cameras=("third_person",), segmentation=False, agreement=False)
CACHE_VERSION = 1
ARRAYS = ("frames", "ee_pos", "gripper", "target_pos", "actions")


@dataclass
class EpisodeFrames:
    """One stored episode as the policy saw it: frames (T+1, H, W, 3) uint8 and, per frame,
    ee_pos (T+1, 3), gripper opening (T+1,) and target_pos (T+1, 3) (NaN without a target);
    actions (T, 7) are what the env got."""

    uid: str
    episode_id: int
    source: str  # the arm that acted (expert, tap_stage2, standard_bc)
    task: str
    scenario: str
    seed: int
    success: bool
    instruction: str
    frames: np.ndarray
    ee_pos: np.ndarray
    gripper: np.ndarray
    target_pos: np.ndarray
    actions: np.ndarray

    @property
    def num_steps(self) -> int:
        return int(len(self.actions))

    def meta(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in ("uid", "episode_id", "source", "task", "scenario",
                                              "seed", "success", "instruction")}


def _safe(name: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).lstrip(".")
    if not safe:
        raise AnalysisError(f"{name!r} names no cached episode")
    return safe


def _load(path: Path) -> EpisodeFrames | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            if int(data["version"]) != CACHE_VERSION:
                return None
            meta = {k: data[k].item() for k in ("uid", "episode_id", "source", "task",
                                                 "scenario", "seed", "success", "instruction")}
            arrays = {k: data[k] for k in ARRAYS}
    except (OSError, ValueError, KeyError):
        return None
    return EpisodeFrames(**meta, **arrays)


def _save(path: Path, ep: EpisodeFrames) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, version=np.array(CACHE_VERSION),
                        **{k: np.array(v) for k, v in ep.meta().items()},
                        **{k: getattr(ep, k) for k in ARRAYS})
    os.replace(tmp, path)


def store_episodes(url: str) -> tuple[list[dict[str, Any]], list[Path]]:
    """A results store's episodes and the folders its media paths resolve in, read-only."""
    store = LabelStore(url, read_only=True)
    try:
        return store.episodes(), url_roots(url)
    finally:
        store.close()


def render(row: dict[str, Any], roots: Sequence[Path]) -> EpisodeFrames:
    """One stored episode restored and rendered (raises NotReplayable / ReplayError)."""
    src = replay_source(row, roots)
    if src.trace.states is None:
        raise AnalysisError(f"episode {row.get('id')}: its trace has no physics states")
    rep = simulate(src, REPLAY)
    target = next((t for t in rep.objects.values() if t.role == "target"), None)
    target_pos = target.pos if target is not None else np.full((rep.num_frames, 3), np.nan)
    return EpisodeFrames(str(row["uid"]), int(row["id"]), str(row.get("model") or ""),
                         src.task, str(row.get("scenario") or ""), int(src.seed),
                         bool(row.get("success")), src.trace.instruction or
                         str(row.get("instruction") or ""),
                         np.asarray(rep.observations, np.uint8), rep.ee_pos.astype(np.float32),
                         rep.gripper_opening.astype(np.float32), target_pos.astype(np.float32),
                         np.asarray(rep.actions, np.float32))


def choose(rows: Sequence[dict[str, Any]], per_source: int, seed: int,
           sources: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Up to `per_source` replayable episodes of each source arm, drawn with `seed`, in id
    order."""
    rng = np.random.default_rng(seed)
    out = []
    for source in sorted({str(r.get("model")) for r in rows}):
        if sources and source not in sources:
            continue
        mine = [r for r in rows if str(r.get("model")) == source and r.get("trace")
                and r.get("source", "sim") == "sim" and r.get("success") is not None]
        pick = rng.permutation(len(mine))[:per_source]
        out += [mine[i] for i in sorted(pick)]
    return sorted(out, key=lambda r: int(r["id"]))


def load_frames(store: str, cache: str | Path, per_source: int = 40, seed: int = 0,
                sources: Sequence[str] | None = None, progress: bool = True
                ) -> tuple[list[EpisodeFrames], list[str]]:
    """The chosen episodes of a results store, from the cache or rendered (and cached); with
    one line per episode that could not be replayed."""
    rows, roots = store_episodes(store)
    out, skipped = [], []
    for row in tqdm(choose(rows, per_source, seed, sources), desc="feature frames",
                    unit="episode", disable=not progress):
        path = Path(cache) / f"{_safe(str(row['uid']))}.npz"
        ep = _load(path) if path.is_file() else None
        if ep is None:
            try:
                ep = render(row, roots)
            except (NotReplayable, ReplayError, AnalysisError) as err:
                skipped.append(f"episode {row.get('id')}: {err}")
                continue
            _save(path, ep)
        out.append(ep)
    if not out:
        raise AnalysisError(f"{store}: no replayable episode ({len(skipped)} skipped)")
    return out, skipped


def cached_episode(uid: str, store: str, cache: str | Path) -> EpisodeFrames:
    """One stored episode by uid, from the cache or rendered (and cached)."""
    path = Path(cache) / f"{_safe(uid)}.npz"
    ep = _load(path) if path.is_file() else None
    if ep is not None:
        return ep
    rows, roots = store_episodes(store)
    row = next((r for r in rows if str(r.get("uid")) == uid), None)
    if row is None:
        raise AnalysisError(f"episode {uid} is not in {store}")
    try:
        ep = render(row, roots)
    except (NotReplayable, ReplayError) as err:
        raise AnalysisError(f"episode {uid}: {err}") from err
    _save(path, ep)
    return ep
