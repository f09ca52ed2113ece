"""`tap data import-lerobot|queue|export-lerobot`: LeRobot v3.0 datasets in and out of the
workbench.

Imported datasets land in the workspace's `datasets/<name>/` (the project's episode format), where
training, the attention page and the failure queue read them; `queue` also puts their episodes
in the failure-labelling queue, as the Workspace page's Import button does."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro
from tqdm import tqdm

from tap_core import intake
from tap_core.cli._tyro import parse_subcommand
from tap_core.data.episode import list_episodes, read_episode
from tap_core.data.lerobot import export_lerobot, import_lerobot, read_lerobot_info
from tap_core.errors import ConfigError
from tap_core.evaluation.lerobot_export import export_rollouts
from tap_core.evaluation.replay import episode_roots
from tap_core.store import LabelStore
from tap_core.workspace import workspace_dir


@dataclass
class ImportLerobotArgs:
    """Convert a LeRobot v3.0 dataset folder into workbench episodes."""

    path: tyro.conf.Positional[Path]  # the dataset folder (holding meta/info.json)
    out: Path | None = None  # episode root (default: the workspace's datasets/<folder name>)
    camera: str | None = None  # camera feature (default: observation.images.image, else the first)
    image_size: int | None = None  # resize frames to this square size (default: native)

    def run(self) -> int:
        info = read_lerobot_info(self.path)
        out = self.out or intake.dataset_home(workspace_dir(), self.path)
        written = import_lerobot(self.path, out, camera_key=self.camera,
                                 image_size=self.image_size)
        print(f"imported {len(written)} of {info['episodes']} episodes "
              f"({info['frames']} frames at {info['fps']} fps) into {out}")
        return 0


@dataclass
class QueueArgs:
    """Import a LeRobot v3.0 dataset into the workspace's datasets/<folder name> and queue its
    episodes for failure labelling (each with an H.264 video), as the Workspace page's Import
    button does; queueing a dataset twice adds each episode once."""

    path: tyro.conf.Positional[Path]  # the dataset folder (holding meta/info.json)
    store: str | None = None  # results store (SQLAlchemy URL; default: the workspace's)

    def run(self) -> int:
        root = workspace_dir()
        written = intake.import_dataset(self.path, root)
        queued = intake.queue_dataset(written, self.path.resolve().name, root, self.store)
        print(f"imported {len(written)} episodes into "
              f"{intake.dataset_home(root, self.path)}; {queued.summary}")
        return 0


@dataclass
class ExportLerobotArgs:
    """Write episode folders, or a store's rollouts with their labels, as a LeRobot v3.0 dataset.

    A store's evaluation rollouts are replayed, and their failure labels become episode
    columns."""

    out: Path  # the dataset folder to create
    episodes: list[Path] = field(default_factory=list)  # episode roots (folders with episodes/)
    store: str | None = None  # or: export this results store's rollouts (SQLAlchemy URL)
    failures_only: bool = False  # with --store: only the failed rollouts
    codec: Literal["auto", "libsvtav1", "h264"] = "auto"  # auto: AV1 when PyAV has it
    overwrite: bool = False  # replace an existing dataset at `out`

    def run(self) -> int:
        if bool(self.episodes) == bool(self.store):
            raise ConfigError("give either --episodes ROOT... or --store URL")
        return self._rollouts() if self.store else self._episodes()

    def _episodes(self) -> int:
        eps = [read_episode(p) for root in self.episodes for p in list_episodes(root)]
        export_lerobot(eps, self.out, codec=self.codec, overwrite=self.overwrite)
        print(f"wrote {len(eps)} episodes to {self.out}")
        return 0

    def _rollouts(self) -> int:

        store = LabelStore(self.store, read_only=True)
        try:
            with tqdm(desc="replaying", unit="episode") as bar:
                def progress(done: int, total: int) -> None:
                    bar.total = total
                    bar.update(done - bar.n)

                _, skipped = export_rollouts(store, episode_roots(store), self.out,
                                             failures_only=self.failures_only,
                                             overwrite=self.overwrite, progress=progress)
        finally:
            store.close()
        for ep_id, why in skipped[:5]:
            print(f"left out episode {ep_id}: {why}")
        print(f"wrote the rollouts to {self.out} ({len(skipped)} left out)")
        return 0


def run(argv: Sequence[str], prog: str) -> int:
    """`tap data import-lerobot|queue|export-lerobot ...`."""
    commands = {"import-lerobot": ImportLerobotArgs, "queue": QueueArgs,
                "export-lerobot": ExportLerobotArgs}
    return parse_subcommand(commands, argv, prog).run()
