"""`tap figures attention --stage1 CKPT --stage2 CKPT [--bc CKPT] --episodes ... --out fig.pdf`
(rows: the chosen frames of the given episodes)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from tap_core import checkpoint, plotting
from tap_core.attention import figures as figs
from tap_core.attention.gradcam import METHODS, NORMALISATIONS, AttentionConfig
from tap_core.cli._tyro import parse_subcommand
from tap_core.errors import AnalysisError


@dataclass
class AttentionArgs:
    """Frame | Stage 1 | Stage 2 (| BC) Grad-CAM grid."""

    stage1: str  # Stage 1 (inverse dynamics) checkpoint
    stage2: str  # Stage 2 (behaviour cloning) checkpoint
    episodes: list[str]  # episode folders or dataset roots (rows)
    out: Path  # figure file: .png (300 dpi), .pdf or .svg
    bc: str | None = None  # Standard BC checkpoint (optional third column)
    frames: list[int] = field(default_factory=list)  # frames per episode (default: the middle)
    max_episodes: int = 8  # at most this many episodes
    target: str = AttentionConfig.target  # action_direction, ... (gradcam.TARGETS) or dim:k
    method: Literal[METHODS] = AttentionConfig.method  # attribution method
    layer: str = AttentionConfig.layer  # spatial layer inside phi
    smoothgrad: int = AttentionConfig.smoothgrad_samples  # SmoothGrad samples (0: off)
    normalisation: Literal[NORMALISATIONS] = "per_map"  # per map, or shared (each model by its own 99th percentile)
    video: Path | None = None  # also write an attention-over-time MP4 of the first episode
    rrd: Path | None = None  # also write a Rerun recording of the first episode

    def config(self) -> AttentionConfig:
        """How each map is computed."""
        return AttentionConfig(target=self.target, method=self.method, layer=self.layer,
                               smoothgrad_samples=self.smoothgrad)

    def run(self) -> int:
        """Write the grid figure (and the video / recording)."""

        fmt = self.out.suffix.lstrip(".").lower()
        if fmt not in plotting.FORMATS:
            raise AnalysisError(f"--out {self.out}: unknown figure format {fmt!r}; allowed: "
                                f"{', '.join(plotting.FORMATS)}")
        named = {"Stage 1": self.stage1, "Stage 2": self.stage2, "Standard BC": self.bc}
        models = {name: checkpoint.load(path) for name, path in named.items() if path}
        episodes = figs.collect_episodes(self.episodes)[: self.max_episodes]
        rows = figs.grid_rows(models, episodes, self.frames, config=self.config())
        grid = figs.attention_grid(rows, list(models), self.normalisation, config=self.config())
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.out.write_bytes(plotting.figure_bytes(grid, fmt))
        print(f"wrote {self.out} ({len(rows)} rows x {len(models) + 1} columns)")
        if self.video or self.rrd:
            self._first_episode(models, *episodes[0])
        return 0

    def _first_episode(self, models: dict, name: str, ep) -> None:

        maps = figs.episode_maps(models, ep, config=self.config())
        if self.video:
            self.video.write_bytes(figs.attention_video(ep.frames, maps, fps=ep.control_hz))
            print(f"wrote {self.video} (episode {name})")
        if self.rrd:
            self.rrd.write_bytes(figs.rerun_recording(ep, maps))
            print(f"wrote {self.rrd} (episode {name}); open with `rerun {self.rrd}`")


def run(argv: Sequence[str], prog: str) -> int:
    """`tap figures attention ...`."""
    return parse_subcommand({"attention": AttentionArgs}, argv, prog).run()
