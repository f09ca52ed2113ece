"""Per-step features of stored rollouts, for the failure detectors: each step's stored physics
state restored and rendered by the replay (`tap_core.evaluation.replay.simulate`), the
episode's own native policy forwarded on those frames as `tap_core.attention.probes.features`
does (phi's pooled map, the keypoint tokens' (x, y) per channel, f_theta's readout), and the
action the env got. Cached per episode as `<cache>/<checkpoint fingerprint>/<uid>.npz`, so a
second run reads them instead of rendering again."""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from tap_core.attention.probes import FEATURES
from tap_core.attention.probes import features as policy_features
from tap_core.data.episode import Episode
from tap_core.errors import AnalysisError
from tap_core.evaluation.protocol import EXPERT, fingerprint
from tap_core.evaluation.replay import POLICY_CAMERA, ReplayConfig, replay_source, simulate
from tap_core.policies.spec import NATIVE, PolicyRef

PARTS = (*FEATURES, "action")  # what one step's feature vector holds, in order
CACHE_VERSION = 1  # bumped when what an entry holds changes
REPLAY = ReplayConfig(size=128, cameras=(POLICY_CAMERA,), segmentation=False, agreement=False)


@dataclass
class EpisodeFeatures:
    """One stored rollout's per-step features (T, F) with what the detectors split by."""

    uid: str
    episode_id: int
    model: str  # the arm (results-store model name)
    task: str
    scenario: str
    success: bool
    parts: dict[str, np.ndarray]  # PARTS -> (T, k) arrays

    @property
    def x(self) -> np.ndarray:
        """The step features (T, F): every part side by side, in PARTS order."""
        return np.concatenate([self.parts[p] for p in PARTS], axis=1).astype(np.float32)

    @property
    def num_steps(self) -> int:
        return int(len(self.parts["action"]))


def native_checkpoint(episode: dict[str, Any], roots: Sequence[Path]) -> Path | None:
    """The native (white-box) checkpoint an episode was run with, found inside `roots`, or
    None for the expert, a policy spec (`qwen_fast:`, a server) or a missing file."""
    ckpt = episode.get("checkpoint") or ""
    if not ckpt or ckpt == EXPERT:
        return None
    try:
        ref = PolicyRef.parse(ckpt)
        if ref.is_expert or ref.kind != NATIVE:
            return None
        return ref.resolve(roots).native_file
    except Exception:  # noqa: BLE001 (a missing or refused path: not a white-box episode here)
        return None


def compute(policy: Any, episode: dict[str, Any], roots: Sequence[Path]) -> dict[str, np.ndarray]:
    """The features of one stored episode: its states restored and rendered at the policy's
    camera (the frames the policy saw, sensor noise included), then the policy's features on
    frames 0 .. T-1 and the T stored actions."""
    src = replay_source(episode, roots)
    if src.trace.states is None:
        raise AnalysisError(f"episode {episode.get('id')}: its trace has no physics states "
                            "(tap traces adds them)")
    replay = simulate(src, REPLAY)
    ep = Episode(frames=replay.observations, actions=replay.actions, states=replay.states,
                 instruction=src.trace.instruction or episode.get("instruction") or "",
                 task=src.task, source="rollout", seed=src.seed)
    out = {k: v.astype(np.float32) for k, v in policy_features(policy, ep).items()}
    out["action"] = np.asarray(replay.actions, np.float32)
    return out


class FeatureCache:
    """Features on disk, one npz per (checkpoint fingerprint, episode uid)."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    def path(self, fp: str, uid: str) -> Path:
        """`<root>/<fingerprint>/<uid>.npz`, each name kept to safe characters."""
        return self.root / _safe(fp) / f"{_safe(uid)}.npz"

    def load(self, fp: str, uid: str, steps: int | None = None) -> dict[str, np.ndarray] | None:
        """The cached parts, or None when absent, unreadable, of another version or of
        another length than `steps`."""
        path = self.path(fp, uid)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                if int(data["version"]) != CACHE_VERSION:
                    return None
                parts = {p: data[p] for p in PARTS}
        except (OSError, ValueError, KeyError):
            return None
        if steps is not None and len(parts["action"]) != steps:
            return None
        return parts

    def save(self, fp: str, uid: str, parts: dict[str, np.ndarray]) -> Path:
        path = self.path(fp, uid)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, version=np.array(CACHE_VERSION), **{p: parts[p] for p in PARTS})
        os.replace(tmp, path)
        return path


def _safe(name: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).lstrip(".")
    if not safe:
        raise AnalysisError(f"{name!r} names no feature cache entry")
    return safe


def _policies(rows: Sequence[dict[str, Any]], roots: Sequence[Path]) -> dict[Path, tuple]:
    """Each distinct native checkpoint of the rows: (fingerprint, loaded policy or None)."""
    found: dict[Path, tuple] = {}
    for row in rows:
        path = native_checkpoint(row, roots)
        if path is not None and path not in found:
            found[path] = (fingerprint(str(path)), None)
    return found


def _load_policy(path: Path):
    from tap_core import checkpoint  # heavy: torch

    return checkpoint.load(path).eval()


def store_features(rows: Sequence[dict[str, Any]], roots: Sequence[Path],
                   cache: FeatureCache, *, progress: bool = True,
                   on_episode: Callable[[int, int], None] | None = None
                   ) -> tuple[list[EpisodeFeatures], list[str]]:
    """The features of every stored episode in `rows` run by a native policy, read from the
    cache or computed (and cached); returns them and one line per episode skipped (the
    expert, a non-native policy, an unfinished outcome, no states), never dropped silently."""
    policies = _policies(rows, roots)
    out, skipped = [], []
    bar = tqdm(total=len(rows), desc="forecast features", unit="episode", disable=not progress)
    for n, row in enumerate(rows):
        bar.update()
        if on_episode:
            on_episode(n + 1, len(rows))
        path = native_checkpoint(row, roots)
        if path is None or row.get("success") is None or row.get("source", "sim") != "sim":
            skipped.append(f"episode {row.get('id')}: {row.get('model') or '?'} is no native "
                           "policy run with an outcome (expert, spec, import or missing)")
            continue
        fp, policy = policies[path]
        parts = cache.load(fp, str(row["uid"]), row.get("steps"))
        if parts is None:
            if policy is None:
                policy = _load_policy(path)
                policies[path] = (fp, policy)
            try:
                parts = compute(policy, row, roots)
            except AnalysisError as err:
                skipped.append(str(err))
                continue
            cache.save(fp, str(row["uid"]), parts)
        out.append(EpisodeFeatures(str(row["uid"]), int(row["id"]), str(row.get("model") or ""),
                                   str(row.get("task") or ""), str(row.get("scenario") or ""),
                                   bool(row["success"]), parts))
    bar.close()
    return out, skipped


def fingerprint_of(rows: Sequence[dict[str, Any]], roots: Sequence[Path]) -> dict[str, str]:
    """Per arm (model name), the fingerprint of the native checkpoint its episodes ran."""
    out = {}
    for row in rows:
        path = native_checkpoint(row, roots)
        if path is not None and row.get("model") not in out:
            out[str(row.get("model"))] = fingerprint(str(path))
    return out
