"""`tap forecast train|evaluate|report`: failure forecasts from a policy's own features
(tap_core.forecast). `train` fits a detector per arm with its conformal bands; `evaluate` runs
the unseen-task and within-task splits and writes the per-episode table, the score curves and
the metric tables; `report` prints the metric table per detector, arm and failure category."""

from __future__ import annotations

import json
import shlex
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
import tyro

from tap_core.cli._tyro import parse_subcommand
from tap_core.errors import ConfigError
from tap_core.forecast import labels as forecast_labels
from tap_core.forecast.conformal import ALPHAS
from tap_core.forecast.protocol import DEFAULT_DETECTORS, evaluate, with_labels
from tap_core.forecast.splits import SPLITS
from tap_core.forecast.tables import markdown, metric_table
from tap_core.workspace import FIXTURES, workspace_path

FIXTURE_STORE = f"sqlite:///{FIXTURES / 'results.db'}"
FIXTURE_TABLE = FIXTURES / "forecast" / "episodes.csv.gz"


@dataclass
class _Data:
    store: str = FIXTURE_STORE  # SQLAlchemy URL of the results store (opened read-only)
    command_line: tyro.conf.Suppress[str] = ""  # what was run, for the files written
    cache: Path | None = None  # feature cache (default: <workspace>/forecast/features)
    episodes: list[int] = field(default_factory=list)  # only these episode ids (default all)
    seed: int = 0  # seeds the splits, the calibration draw and the detectors

    def load(self):
        from tap_core.forecast.features import FeatureCache, store_features  # heavy: torch

        rows, labels, roots = forecast_labels.store_episodes(self.store)
        if self.episodes:
            keep = set(self.episodes)
            rows = [r for r in rows if int(r["id"]) in keep]
        cache = FeatureCache(self.cache or workspace_path() / "forecast" / "features")
        feats, skipped = store_features(rows, roots, cache)
        if not feats:
            raise ConfigError(f"{self.store}: no episode of a native policy with an outcome "
                              f"({len(skipped)} skipped)")
        return rows, labels, roots, feats, skipped


@dataclass
class TrainArgs(_Data):
    """Fit a detector per arm on all its episodes, bands calibrated on held-out successes."""

    detectors: list[str] = field(default_factory=lambda: ["mlp"])  # detectors to fit
    out: Path = Path("workspace/forecast/detectors")  # folder for <arm>-<detector>.npz/.json

    def run(self) -> int:
        from tap_core.forecast.features import fingerprint_of  # heavy: torch
        from tap_core.forecast.trained import save_detector, train_detector  # heavy: torch

        rows, _, roots, feats, skipped = self.load()
        prints = fingerprint_of(rows, roots)
        for arm in sorted({e.model for e in feats}):
            mine = [e for e in feats if e.model == arm]
            for name in self.detectors:
                trained = train_detector(mine, name, self.seed, fingerprint=prints.get(arm, ""))
                trained.meta["command"] = self.command_line
                path = save_detector(trained, self.out)
                h = ", ".join(f"h@{a:g}={b.h:.2f} (n_cal {b.n_cal})"
                              for a, b in trained.bands.items())
                print(f"{arm} {name}: {len(mine)} episodes; {h}; wrote {path}")
        print(f"{len(skipped)} episodes skipped (no native policy or outcome)")
        return 0


@dataclass
class EvaluateArgs(_Data):
    """Run the splits: per-episode table, score curves, metric tables."""

    splits: list[Literal["unseen_task", "within_task"]] = field(
        default_factory=lambda: list(SPLITS))
    """unseen_task: leave one task out; within_task: 5 folds stratified by task and outcome"""
    detectors: list[str] = field(default_factory=lambda: list(DEFAULT_DETECTORS))
    """mlp, lstm (probes), mahalanobis, knn (success-only), elapsed_time (the floor)"""
    out: Path = Path("workspace/forecast")  # episodes.csv.gz, curves.npz, metrics*.csv, run.json
    boot: int = 1000  # bootstrap resamples for the ROC-AUC intervals
    curve_splits: list[str] = field(default_factory=lambda: list(SPLITS))
    """splits whose per-step score curves and thresholds go into curves.npz (float16)"""
    curve_detectors: list[str] = field(default_factory=lambda: list(DEFAULT_DETECTORS))
    """detectors whose curves go into curves.npz"""

    def run(self) -> int:
        rows, labels, _, feats, skipped = self.load()
        tables, curves, notes = [], {}, []
        for split in self.splits:
            table, c = evaluate(feats, split, self.detectors, self.seed, notes=notes)
            tables.append(table)
            curves |= c
        table = with_labels(pd.concat(tables, ignore_index=True), labels)
        self.out.mkdir(parents=True, exist_ok=True)
        table.to_csv(self.out / "episodes.csv.gz", index=False)
        kept = {k: v.astype(np.float16) for k, v in curves.items()
                if k.split("/")[0] in self.curve_splits
                and k.split("/")[1] in self.curve_detectors}
        np.savez_compressed(self.out / "curves.npz", **kept)
        metrics = metric_table(table, "category", self.boot, self.seed)
        metrics.to_csv(self.out / "metrics.csv", index=False)
        metric_table(table, "scenario", self.boot, self.seed).to_csv(
            self.out / "metrics_scenario.csv", index=False)
        run = {"command": self.command_line, "seed": self.seed,
               "store": self.store, "splits": list(self.splits), "alphas": list(ALPHAS),
               "detectors": list(self.detectors), "episodes": len(feats),
               "skipped": len(skipped), "folds_left_out": notes,
               "arms": {a: int(sum(e.model == a for e in feats)) for a in
                        sorted({e.model for e in feats})}}
        (self.out / "run.json").write_text(json.dumps(run, indent=1))
        for note in notes:
            print(note)
        for split in self.splits:
            print(f"## {split}\n")
            print(markdown(metrics[(metrics.split == split) & (metrics.category == "all")]))
            print()
        print(f"wrote {self.out}/episodes.csv.gz, curves.npz, metrics.csv, metrics_scenario.csv, "
              f"run.json ({len(feats)} episodes, {len(skipped)} skipped)")
        return 0


@dataclass
class ReportArgs:
    """Print the metric table per detector, arm and failure category (or scenario)."""

    table: Path = FIXTURE_TABLE  # episodes.csv.gz written by `tap forecast evaluate`
    split: Literal["unseen_task", "within_task"] = "unseen_task"
    by: Literal["category", "scenario"] = "category"
    boot: int = 1000  # bootstrap resamples for the ROC-AUC intervals
    seed: int = 0  # seeds the bootstrap

    def run(self) -> int:
        if not self.table.is_file():
            raise ConfigError(f"{self.table}: no episode table; run `tap forecast evaluate`")
        table = pd.read_csv(self.table)
        table = table[table["split"] == self.split]
        if table.empty:
            raise ConfigError(f"{self.table} holds no {self.split} rows")
        metrics = metric_table(table, self.by, self.boot, self.seed)
        print(f"{self.split} split, {table['episode_id'].nunique()} episodes, "
              f"seed {int(table['seed'].iloc[0])}, {self.boot} bootstrap resamples\n")
        print(markdown(metrics, self.by))
        return 0


COMMANDS = {"train": TrainArgs, "evaluate": EvaluateArgs, "report": ReportArgs}


def run(argv: Sequence[str], prog: str) -> int:
    """Parse the subcommand and run it."""
    args = parse_subcommand(COMMANDS, argv, prog)
    args.command_line = f"{prog} {shlex.join(argv)}"
    return args.run()
