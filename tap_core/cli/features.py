"""`tap features train|report|steer`: sparse dictionaries of what a policy's layers hold
(tap_core.features). `train` learns a TopK dictionary per model and layer on stored episodes'
frames and measures it; `report` prints the reconstruction table and each model's top features
with their correlations and generality; `steer` runs the policy in closed loop with a feature
added or ablated, beside unsteered runs from the same seeds, and tests the paired differences;
`compare` sets arms of several training seeds against each other (general against memorised)."""

from __future__ import annotations

import json
import shlex
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pandas as pd
import tyro

from tap_core.cli._tyro import parse_subcommand
from tap_core.errors import ConfigError
from tap_core.workspace import FIXTURES, workspace_path

FIXTURE_STORE = f"sqlite:///{FIXTURES / 'results.db'}"
FIXTURE_DIR = FIXTURES / "features"
FIXTURE_MODELS = [f"{n}=fixtures/checkpoints/{f}" for n, f in (
    ("tap_stage2", "stage2.safetensors"), ("standard_bc", "bc.safetensors"),
    ("tap_stage1", "stage1.safetensors"))]  # the two that act first: steering needs them


def _named(pairs: Sequence[str]) -> dict[str, str]:
    out = {}
    for pair in pairs:
        name, sep, path = pair.partition("=")
        if not sep or not name or not path:
            raise ConfigError(f"model {pair!r}: expected NAME=PATH")
        out[name] = path
    return out


@dataclass
class TrainArgs:
    """Learn and measure a TopK dictionary per model and layer on stored episodes' frames."""

    models: list[str] = field(default_factory=lambda: list(FIXTURE_MODELS))
    """NAME=PATH of native checkpoints, or NAME=SPEC of a qwen_fast: policy or a remote: server
    whose replies carry `features` (default: the fixture Stage 2, BC and Stage 1)"""
    store: str = FIXTURE_STORE  # results store whose episodes give the frames (read-only)
    per_source: int = 50  # episodes drawn per arm that acted (expert, TAP, BC)
    layers: list[Literal["phi_map", "phi_pooled", "keypoints", "readout", "hidden", "served"]
                 ] = field(default_factory=list)
    """layers to learn (default: every layer each model has: a native checkpoint's phi_map,
    phi_pooled, keypoints, readout; a qwen_fast policy's hidden; a server's served)"""
    k: list[int] = field(default_factory=lambda: [8, 16, 32])  # the L0s swept
    expansion: int = 4  # features per input dimension
    steps: int = 2000  # Adam steps per dictionary
    batch_topk: bool = False  # BatchTopK instead of TopK
    cache: Path | None = None  # rendered frames (default <workspace>/features/frames)
    out: Path = Path("workspace/features/dictionaries")
    seed: int = 0  # seeds the episode draw, the held-out split and the training
    threads: int = 1  # torch threads
    command_line: tyro.conf.Suppress[str] = ""

    def run(self) -> int:
        import torch  # heavy

        from tap_core.features import data, pipeline, report  # heavy: mujoco, torch

        torch.set_num_threads(self.threads)
        frames = self.cache or workspace_path() / "features" / "frames"
        episodes, skipped = data.load_frames(self.store, frames, self.per_source, self.seed)
        recipe = pipeline.Recipe(tuple(self.layers), tuple(self.k), self.expansion, self.steps,
                                 self.batch_topk, seed=self.seed)
        recon, _ = pipeline.train_models(_named(self.models), episodes, self.out, recipe)
        run = json.loads((self.out / "run.json").read_text())
        run |= {"command": self.command_line, "store": self.store, "skipped": skipped}
        (self.out / "run.json").write_text(json.dumps(run, indent=1))
        print(report.reconstruction_markdown(recon))
        print(f"\nwrote {self.out} ({len(episodes)} episodes, {len(skipped)} skipped)")
        return 0


@dataclass
class ReportArgs:
    """Print the reconstruction table and each model's top features."""

    dir: Path = FIXTURE_DIR  # a folder written by `tap features train`
    top: int = 5  # features per model and layer

    def run(self) -> int:
        from tap_core.features.report import report_markdown

        print(report_markdown(self.dir, self.top))
        return 0


@dataclass
class SteerArgs:
    """Steer or ablate features in closed loop; paired against unsteered runs."""

    model: str = "tap_stage2"  # a model of the dictionary folder (one that acts: Stage 2,
    # BC, a qwen_fast policy; a served one is refused: its weights are in another process)
    dir: Path = FIXTURE_DIR  # a folder written by `tap features train`
    feature: list[str] = field(default_factory=list)
    """LAYER:FEATURE:ALPHA (alpha x its typical activation added) or LAYER:FEATURE:ablate"""
    auto: int = 0  # also steer this many general features, chosen by their correlations
    alpha: float = 4.0  # the alpha of the auto-chosen features (their sign: +)
    ablate: bool = False  # also ablate each auto-chosen feature
    tasks: list[str] = field(default_factory=lambda: ["put_carrot_on_plate",
                                                      "push_pumpkin_left"])
    episodes: int = 20  # seeds per task (paired: each condition meets the same)
    split: Literal["val", "test"] = "test"
    scenario: str = "standard"
    max_steps: int | None = None  # cut each episode at this many steps (default: the task's)
    out: Path = Path("workspace/features/steering")  # episodes.csv, effects.csv, run.json
    boot: int = 2000
    seed: int = 0
    command_line: tyro.conf.Suppress[str] = ""

    def run(self) -> int:
        import torch  # heavy

        from tap_core.features.steering_plan import plan, run_plan

        torch.set_num_threads(1)
        conditions, predicted = plan(self.dir, self.model, self.feature, self.auto, self.alpha,
                                     self.ablate)
        table, effects = run_plan(self.dir, self.model, conditions, predicted, self.tasks,
                                  self.episodes, self.split, self.scenario, self.boot, self.seed,
                                  self.max_steps)
        self.out.mkdir(parents=True, exist_ok=True)
        table.to_csv(self.out / "episodes.csv", index=False)
        effects.to_csv(self.out / "effects.csv", index=False, float_format="%.4g")
        (self.out / "run.json").write_text(json.dumps(
            {"command": self.command_line, "model": self.model, "tasks": self.tasks,
             "episodes": self.episodes, "split": self.split, "scenario": self.scenario,
             "max_steps": self.max_steps, "predicted": predicted}, indent=1))
        with pd.option_context("display.width", 200, "display.max_columns", 20):
            print(effects.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
        print(f"\nwrote {self.out}/episodes.csv, effects.csv, run.json")
        return 0


@dataclass
class CompareArgs:
    """General against memorised over training seeds: each arm's dictionaries, one model per
    seed, against a baseline arm's, paired seed by seed, with bootstrap intervals."""

    arm: list[str]
    """ARM=MODEL[,MODEL...]: an arm's models, one per training seed, in seed order (seed i
    of each arm is paired with seed i of the baseline)"""
    dir: list[Path] = field(default_factory=lambda: [FIXTURE_DIR])
    """folders written by `tap features train` holding the models named (each model once)"""
    baseline: str = ""  # the arm the others are compared against (default: the last named)
    boot: int = 2000  # bootstrap resamples
    seed: int = 0
    out: Path | None = None  # also write seeds.csv, per_seed.csv and over_seeds.csv here

    def run(self) -> int:
        from tap_core.features import report, seeds  # heavy: mujoco, torch

        table = report.markdown_table

        arms = dict(seeds.parse_arm(a) for a in self.arm)
        if len(arms) != len(self.arm):
            raise ConfigError("each arm once")
        recon, feats = seeds.read_folders(self.dir)
        baseline = self.baseline or list(arms)[-1]
        per_arm = seeds.seed_table(feats, arms)
        per_seed, over = seeds.comparison(feats, arms, baseline, boot=self.boot, seed=self.seed)
        print("## Kept dictionaries\n\n" + table(seeds.recon_table(recon, arms)))
        print("\n## Generality per arm and seed\n\n" + table(per_arm))
        print(f"\n## Against {baseline}, per seed (95% interval over the features)\n\n"
              + table(per_seed[["arm", "layer", "stat", "seed", "model", "baseline", "value",
                              "baseline_value", "diff", "lo", "hi"]]))
        print(f"\n## Against {baseline}, over seeds (mean difference; hierarchical and "
              "seed-only 95% bootstrap intervals)\n\n" + table(over))
        if self.out:
            self.out.mkdir(parents=True, exist_ok=True)
            per_arm.to_csv(self.out / "seeds.csv", index=False, float_format="%.4g")
            per_seed.to_csv(self.out / "per_seed.csv", index=False, float_format="%.4g")
            over.to_csv(self.out / "over_seeds.csv", index=False, float_format="%.4g")
        return 0


COMMANDS = {"train": TrainArgs, "report": ReportArgs, "steer": SteerArgs,
            "compare": CompareArgs}


def run(argv: Sequence[str], prog: str) -> int:
    """Parse the subcommand and run it."""
    args = parse_subcommand(COMMANDS, argv, prog)
    if hasattr(args, "command_line"):
        args.command_line = f"{prog} {shlex.join(argv)}"
    return args.run()
