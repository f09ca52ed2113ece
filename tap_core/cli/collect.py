"""`tap collect play|expert`: random play (Algorithm 1) and scripted expert demos."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from tap_core.cli._tyro import parse_subcommand
from tap_core.data import collect
from tap_core.data.play import PlayConfig
from tap_core.errors import DataError


@dataclass
class PlayArgs:
    """Random play (Algorithm 1), 25 Hz executed, 5 Hz stored."""

    hours: float  # robot-hours of play to generate
    out: Path  # dataset root (episodes go to OUT/episodes)
    workers: int = 1  # worker processes
    seed: int = 0  # seed of the whole run
    play: tyro.conf.OmitArgPrefixes[PlayConfig] = field(default_factory=PlayConfig)
    """Algorithm 1 and executor parameters (tap_core.data.play.PlayConfig)"""

    def run(self) -> int:
        """Generate the play and print its summary."""
        s = collect.collect_play(self.hours, self.out, self.workers, self.seed, self.play)
        print(f"play: {s['episodes_written']} episodes written, "
              f"{s['episodes_skipped_existing']} already on disk, of {s['episodes_total']}"
              f" ({s['robot_seconds_simulated'] / 3600:.3f} robot-hours simulated in "
              f"{s['wall_seconds']:.1f} s) under {self.out}")
        if s["robot_seconds_simulated"] > 0:
            print(f"play: contact in {100 * s['contact_share']:.1f}% of 5 Hz steps "
                  f"(both fingers: {100 * s['grasp_share']:.1f}%), "
                  f"{s['objects_moved_per_episode']:.2f} objects moved per episode")
        return 0


@dataclass
class ExpertArgs:
    """Scripted-expert demonstrations of one task."""

    task: str  # task name (tap_core.sim.TASKS, or SHARED_SCENE: the shared table)
    episodes: int  # successful episodes wanted
    out: Path  # dataset root (episodes go to OUT/episodes)
    scenario: str = "standard"  # perturbation preset (SCENARIOS)
    seed: int = 0  # seed of the whole run
    noise: float = 0.0  # human-like noise of the expert
    source: Literal["expert", "other_task"] = "expert"
    """other_task: task-irrelevant demos, stored without instruction, failed attempts kept"""
    workers: int = 1  # worker processes
    keep_failed: bool = False  # store failed attempts too (always so for --source other_task)
    max_attempts: int | None = None  # give up after this many attempts (default 3 N + 10)

    def run(self) -> int:
        """Collect the demos, print what happened; DataError when too few succeeded."""
        try:
            s = collect.collect_expert(self.task, self.episodes, self.out, self.workers,
                                       self.scenario, self.seed, self.noise, self.source,
                                       self.keeps_failed, self.max_attempts)
        finally:
            collect._shutdown_pools()
        print(self._summary(s))
        if s["kept"] < s["target"]:  # (with failures kept, only when max_attempts ran out)
            tried = s["attempted"] + s["existing"] + s["failed_earlier"]
            raise DataError(f"only {s['kept']} of {s['target']} successful episodes in {tried}"
                            f" attempts; raise --max-attempts or check the expert for task "
                            f"{self.task!r}")
        return 0

    @property
    def keeps_failed(self) -> bool:
        """Failed attempts are stored when asked, and always for task-irrelevant demos."""
        return self.keep_failed or self.source == "other_task"

    def _summary(self, s: dict) -> str:
        earlier = s["failed_earlier"]
        return (f"expert {self.task} ({self.scenario}): {s['written']} episodes written, "
                f"{s['existing']} already on disk; {s['failed']} of {s['attempted']} attempts "
                "failed" + (" (kept)" if self.keeps_failed else " (not stored)")
                + (f", {earlier} failed in earlier runs (skipped)" if earlier else "")
                + f"; {s['kept']}/{s['target']} under {self.out}")


def run(argv: Sequence[str], prog: str) -> int:
    """`tap collect play ...` or `tap collect expert ...`."""
    return parse_subcommand({"play": PlayArgs, "expert": ExpertArgs}, argv, prog).run()
