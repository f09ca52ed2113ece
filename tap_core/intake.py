"""A LeRobot v3.0 dataset into the workspace and the failure-labelling queue: what the
Workspace page's Import button and `tap data queue` both do. The episodes land in
`datasets/<name>` (where training and the Attention page read them), and, queued, enter the
Failure labelling page as imported items with an H.264 video each in `imported_videos/<name>`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tap_core.data.lerobot import import_lerobot
from tap_core.failures.lerobot_queue import queue_episodes, queue_summary
from tap_core.store import LabelStore
from tap_core.workspace import default_db_url

DATASETS_DIR = "datasets"  # imported datasets, one folder each
VIDEOS_DIR = "imported_videos"  # the queued episodes' videos, one folder per dataset


@dataclass
class Queued:
    """What queueing a dataset's episodes did."""

    ids: list[tuple[str, int]]  # (episode folder name, results-store id) of each
    summary: str  # in words: how many entered the failure queue, how many were kept out


def dataset_home(root: Path, folder: Path) -> Path:
    """Where a dataset folder's episodes land in the workspace: `datasets/<folder name>`."""
    return Path(root) / DATASETS_DIR / Path(folder).resolve().name


def import_dataset(folder: Path, root: Path, *, camera: str | None = None,
                   image_size: int | None = None) -> list[Path]:
    """Import a LeRobot dataset folder into the workspace's `datasets/<name>`; the episode
    folders written."""
    return import_lerobot(folder, dataset_home(root, folder), camera_key=camera,
                          image_size=image_size)


def queue_dataset(written: list[Path], name: str, root: Path,
                  store_url: str | None = None) -> Queued:
    """Queue imported episode folders for failure labelling in the results store (the
    workspace's by default), their videos under `imported_videos/<name>`; queueing one twice
    adds it once."""
    store = LabelStore(store_url or default_db_url(root))
    try:
        ids = queue_episodes(store, written, Path(root) / VIDEOS_DIR / name, Path(root))
        return Queued(ids, queue_summary(store, ids))
    finally:
        store.close()
