"""Workbench episodes (a LeRobot import: real-robot data) into the failure queue: each an
episode of the store (source "import") with an H.264 video of its frames, queued once."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from tap_core.data.episode import read_episode
from tap_core.errors import LabelStoreError
from tap_core.store import LabelStore
from tap_core.video import write_mp4


def queue_summary(store: LabelStore, queued: list[tuple[str, int]]) -> str:
    """What queueing did, in words: how many entered the failure queue (failures and episodes
    of unknown outcome) and how many successes were stored but kept out of it."""
    outcomes = [store.episode(ep_id).get("success") for _, ep_id in queued]
    failures = sum(1 for o in outcomes if o is not True)
    successes = len(outcomes) - failures
    text = f"{failures} {'is' if failures == 1 else 'are'} in the failure queue"
    if successes:
        text += (f" ({successes} successful {'episode is' if successes == 1 else 'episodes are'}"
                 " stored but not queued for failure labelling)")
    return text


def queue_episodes(store: LabelStore, episode_dirs: list[Path], dest: Path,
                   media_root: Path) -> list[tuple[str, int]]:
    """Put workbench episodes (e.g. a LeRobot dataset's, once imported) into the failure queue
    as source "import" items (outcome unknown unless the dataset records it), each with an
    H.264 video of its frames in `dest`. The episode folder (relative to `media_root`) is kept in extras `episode_dir`, so
    the label export can write the episode back with its labels. The uid comes from the
    folder's name and metadata, so queueing an episode twice adds it once. Returns (episode
    folder name, store id) of each."""
    out = []
    for path in episode_dirs:
        path = Path(path)
        try:
            rel = str(path.resolve().relative_to(Path(media_root).resolve()))
        except ValueError:
            raise LabelStoreError(f"episode {path} lies outside {media_root}; import the "
                                  "dataset into the workspace first") from None
        digest = hashlib.sha256(f"{rel}|{(path / 'meta.json').read_text()}".encode())
        uid = f"episode-{digest.hexdigest()[:28]}"
        known = store.episode_by_uid(uid)
        if known is not None:
            out.append((path.name, known))
            continue
        ep = read_episode(path)
        lerobot = ep.meta.get("lerobot") or {}
        video = write_mp4(Path(dest) / f"{path.name}-{uid[8:16]}.mp4", np.asarray(ep.frames),
                          fps=ep.control_hz)
        out.append((path.name, store.add_episode(
            uid=uid, source="import", model=str(lerobot.get("robot_type") or "imported"),
            task=ep.task, instruction=ep.instruction, steps=ep.num_steps,
            success=ep.meta.get("success"),  # None (unknown) unless the dataset said
            video=str(video.resolve().relative_to(Path(media_root).resolve())),
            extras={"episode_dir": rel, "dataset": path.parent.parent.name,
                    "lerobot_episode_index": lerobot.get("episode_index")})))
    return out
