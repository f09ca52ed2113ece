"""Evaluation rollouts as a LeRobot v3.0 dataset, with their failure labels and suggestion as
episode-level columns (LeRobot has no failure-label schema): each stored sim episode is
replayed (its stored states restored; older traces drive their stored actions) for the frames
the policy saw and its states, and each queued workbench episode (a LeRobot import labelled on
the Failure labelling page) is read from its folder; then `tap_core.data.lerobot.export_lerobot`
writes them."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tap_core.data.episode import Episode, read_episode
from tap_core.data.lerobot import export_lerobot
from tap_core.errors import DataError, TapError
from tap_core.evaluation.replay.config import MIN_SIZE, ReplayConfig
from tap_core.evaluation.replay.simulation import simulate
from tap_core.evaluation.replay.source import replay_source
from tap_core.store import LabelStore


def _label_columns(store: LabelStore, ep: dict[str, Any]) -> dict[str, Any]:
    """The episode's current label (adjudicated first, else the latest) and suggestion."""
    labels = sorted(store.labels(ep["id"]), key=lambda lab: (lab.role == "adjudicator",
                                                             lab.id))
    last = labels[-1] if labels else None
    return {
        "tap.model": str(ep.get("model") or ""),
        "tap.scenario": str(ep.get("scenario") or ""),
        "tap.failure_category": last.category if last else "",
        "tap.failure_subtype": (last.subtype or "") if last else "",
        "tap.failure_onset": int(last.onset_frame) if last and last.onset_frame is not None
        else -1,
        "tap.annotator": last.annotator if last else "",
        "tap.suggestion": json.dumps(ep.get("suggestion") or {}),
    }


def _rollout(ep: dict[str, Any], roots: Sequence[Path]) -> Episode:
    """A sim episode's frames and states, from its replay (the cameras are not exported: the
    smallest size is cheapest)."""
    replay = simulate(replay_source(ep, roots), ReplayConfig(size=MIN_SIZE, agreement=False))
    return Episode(
        frames=replay.observations, actions=replay.actions.astype("float32"),
        states=replay.states, instruction=str(ep.get("instruction") or ""),
        task=str(ep.get("task") or ""), source="rollout", seed=int(ep.get("seed") or 0),
        meta={"success": bool(ep.get("success")), "episode_id": int(ep["id"])})


def _queued(ep: dict[str, Any], roots: Sequence[Path]) -> Episode:
    """A queued workbench episode as it was imported, read from its folder inside one of
    `roots` (a folder leading outside them is not read)."""
    rel = str(ep["extras"]["episode_dir"])
    for root in roots:
        top = Path(root).resolve()
        path = (top / rel).resolve()
        if path.is_relative_to(top) and (path / "meta.json").is_file():
            episode = read_episode(path)
            episode.meta = {**episode.meta, "episode_id": int(ep["id"])}
            return episode
    raise DataError(f"its episode folder {rel} is not inside {', '.join(map(str, roots))}")


def export_rollouts(store: LabelStore, roots: Sequence[Path], out: Path, *,
                    failures_only: bool = False, overwrite: bool = False,
                    progress: Callable[[int, int], None] | None = None
                    ) -> tuple[Path, list[tuple[int, str]]]:
    """Write the store's replayable sim episodes, and its queued workbench episodes (a
    LeRobot import's, see lerobot_queue.queue_episodes), to `out` with their labels; returns the
    dataset folder and the (episode id, reason) of every episode left out."""
    rows = [e for e in store.episodes(failures_only=failures_only)
            if e.get("source") == "sim" or (e.get("extras") or {}).get("episode_dir")]
    episodes, columns, skipped = [], {}, []
    for i, ep in enumerate(rows):
        try:
            episode = (_rollout(ep, roots) if ep.get("source") == "sim"
                       else _queued(ep, roots))
        except TapError as err:
            skipped.append((int(ep["id"]), str(err)))
            continue
        columns[len(episodes)] = _label_columns(store, ep)
        episodes.append(episode)
        if progress:
            progress(i + 1, len(rows))
    if not episodes:
        raise DataError(f"no replayable sim or queued episode in the store ({len(skipped)} "
                        "left out"
                        + (f"; first: {skipped[0][1]}" if skipped else "") + ")")
    return export_lerobot(episodes, out, episode_columns=columns, overwrite=overwrite), skipped
