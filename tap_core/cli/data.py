"""`tap data import-lerobot|export-lerobot`: LeRobot v3.0 datasets in and out of the workbench.

Imported datasets land in the workspace's `datasets/<name>/` (the project's episode format), where
training, the attention page and the failure queue read them."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from tap_core.cli._tyro import parse_subcommand


@dataclass
class ImportLerobotArgs:
    """Convert a LeRobot v3.0 dataset folder into workbench episodes."""

    path: tyro.conf.Positional[Path]  # the dataset folder (holding meta/info.json)
    out: Path | None = None  # episode root (default: the workspace's datasets/<folder name>)
    camera: str | None = None  # camera feature (default: observation.images.image, else the first)
    image_size: int | None = None  # resize frames to this square size (default: native)

    def run(self) -> int:
        from tap_core.data.lerobot import import_lerobot, read_lerobot_info
        from tap_core.workspace import workspace_dir

        info = read_lerobot_info(self.path)
        out = self.out or workspace_dir() / "datasets" / self.path.resolve().name
        written = import_lerobot(self.path, out, camera_key=self.camera,
                                 image_size=self.image_size)
        print(f"imported {len(written)} of {info['episodes']} episodes "
              f"({info['frames']} frames at {info['fps']} fps) into {out}")
        return 0


@dataclass
class ExportLerobotArgs:
    """Write workbench episode folders as one LeRobot v3.0 dataset."""

    episodes: list[Path]  # episode roots (folders holding episodes/)
    out: Path  # the dataset folder to create
    codec: Literal["auto", "libsvtav1", "h264"] = "auto"  # auto: AV1 when PyAV has it
    overwrite: bool = False  # replace an existing dataset at `out`

    def run(self) -> int:
        from tap_core.data.episode import list_episodes, read_episode
        from tap_core.data.lerobot import export_lerobot

        eps = [read_episode(p) for root in self.episodes for p in list_episodes(root)]
        export_lerobot(eps, self.out, codec=self.codec, overwrite=self.overwrite)
        print(f"wrote {len(eps)} episodes to {self.out}")
        return 0


def run(argv: Sequence[str], prog: str) -> int:
    """`tap data import-lerobot|export-lerobot ...`."""
    commands = {"import-lerobot": ImportLerobotArgs, "export-lerobot": ExportLerobotArgs}
    return parse_subcommand(commands, argv, prog).run()
