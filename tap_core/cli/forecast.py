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

import numpy as np
import pandas as pd
import tyro

from tap_core.cli._tyro import parse_subcommand
from tap_core.errors import ConfigError
from tap_core.evaluation.tables.train_seeds import has_train_seeds
from tap_core.forecast import labels as forecast_labels
from tap_core.forecast.conformal import ALPHAS
from tap_core.forecast.protocol import (
    DEFAULT_DETECTORS,
    NEEDS_SPREAD,
    evaluate,
    with_labels,
)
from tap_core.forecast.splits import SPLITS, Split
from tap_core.forecast.tables import (
    BY,
    METRIC_FILES,
    By,
    markdown,
    metric_table,
    seed_markdown,
    seed_table,
)
from tap_core.workspace import FIXTURES, workspace_path

FIXTURE_STORE = f"sqlite:///{FIXTURES / 'results.db'}"
FIXTURE_TABLE = FIXTURES / "forecast" / "episodes.csv.gz"


def _features():
    """tap_core.forecast.features, imported when a command needs it (heavy: torch)."""
    from tap_core.forecast import features  # heavy: torch

    return features


@dataclass
class _Data:
    store: str = FIXTURE_STORE  # SQLAlchemy URL of the results store (opened read-only)
    command_line: tyro.conf.Suppress[str] = ""  # what was run, for the files written
    cache: Path | None = None  # feature cache (default: <workspace>/forecast/features)
    episodes: list[int] = field(default_factory=list)  # only these episode ids (default all)
    seed: int = 0  # seeds the splits, the calibration draw and the detectors
    stac_copies: int = 4  # stac: noisy copies of each frame
    stac_pixel_sigma: float = 4.0  # stac: Gaussian pixel noise, in uint8 levels
    stac_shift: int = 2  # stac: random shift of each copy, up to this many pixels each way
    plan: bool = False  # say what the run would compute (cache misses, forwards) and stop

    def consistency(self, detectors: Sequence[str]):
        """The noise of the action-consistency detector, when one of `detectors` reads it."""
        if not NEEDS_SPREAD & set(detectors):
            return None
        if self.stac_copies < 2 or self.stac_pixel_sigma < 0 or self.stac_shift < 0:
            raise ConfigError("stac needs --stac-copies >= 2 and a noise >= 0")
        return _features().ConsistencyConfig(self.stac_copies, self.stac_pixel_sigma, self.stac_shift,
                                 self.seed)

    def rows(self):
        rows, labels, roots = forecast_labels.store_episodes(self.store)
        if self.episodes:
            keep = set(self.episodes)
            rows = [r for r in rows if int(r["id"]) in keep]
        return rows, labels, roots

    def feature_cache(self):
        return _features().FeatureCache(self.cache or workspace_path() / "forecast" / "features")

    def load(self, detectors: Sequence[str] = ()):
        rows, labels, roots = self.rows()
        notes: list[str] = []
        feats, skipped = _features().store_features(rows, roots, self.feature_cache(), notes=notes,
                                        consistency=self.consistency(detectors))
        for note in notes:
            print(note)
        if not feats:
            raise ConfigError(f"{self.store}: no episode of a policy with an outcome "
                              f"({len(skipped)} skipped)")
        return rows, labels, roots, feats, skipped

    def print_plan(self, detectors: Sequence[str], folds: str = "") -> int:
        """What a run would compute: per feature source, the episodes and steps whose features
        or action spread are not cached yet (each such episode is restored and rendered once;
        features cost one forward per step, the spread `stac_copies`)."""
        features = _features()
        rows, _, roots = self.rows()
        cache, spread = self.feature_cache(), self.consistency(detectors)
        counts: dict[str, list[int]] = {}
        for row in rows:
            src = features.feature_source(row, roots)
            if src is None or row.get("success") is None:
                continue
            c = counts.setdefault(f"{row.get('model')} ({src.kind})", [0] * 6)
            steps = int(row.get("steps") or 0)
            uid = str(row["uid"])
            c[0], c[1] = c[0] + 1, c[1] + steps
            if src.kind == "served":  # its cache key is what the server says: not asked here
                c[2], c[3], c[4], c[5] = c[2] + 1, c[3] + steps, c[4] + 1, c[5] + steps
                continue
            parts = features.KIND_PARTS[src.kind]
            if cache.load(src.fingerprint, uid, row.get("steps"), parts) is None:
                c[2], c[3] = c[2] + 1, c[3] + steps
            if spread is not None and src.kind != "actions" and cache.load(
                    src.fingerprint, uid, row.get("steps"), (features.CONSISTENCY,),
                    spread.tag) is None:
                c[4], c[5] = c[4] + 1, c[5] + steps
        print(f"plan for {self.store} (cache {cache.root}); detectors {', '.join(detectors)}"
              + (f"; {folds}" if folds else ""))
        for arm, (n, steps, fe, fs, se, ss) in sorted(counts.items()):
            line = f"- {arm}: {n} episodes, {steps} steps; features to compute: {fe} episodes"
            line += f" ({fs} forwards)"
            if spread is not None:
                line += (f"; action spread to compute: {se} episodes ({ss} steps x "
                         f"{spread.k} copies = {ss * spread.k} forwards)")
            print(line)
        if any(arm.endswith("(served)") for arm in counts):
            print("- served: counted as not cached; the run asks each server whether it serves "
                  "features (else its episodes get the action-only features)")
        renders = sum(max(c[2], c[4]) for c in counts.values())
        print(f"{renders} episodes to restore and render; nothing was computed (--plan)")
        return 0


@dataclass
class TrainArgs(_Data):
    """Fit a detector per arm on all its episodes, bands calibrated on held-out successes."""

    detectors: list[str] = field(default_factory=lambda: ["mlp"])  # detectors to fit
    out: Path = Path("workspace/forecast/detectors")  # folder for <arm>-<detector>.npz/.json

    def run(self) -> int:
        from tap_core.forecast.trained import save_detector, train_detector  # heavy: torch

        if self.plan:
            return self.print_plan(self.detectors)
        rows, _, roots, feats, skipped = self.load(self.detectors)
        prints = _features().fingerprint_of(rows, roots)
        for arm in sorted({e.model for e in feats}):
            mine = [e for e in feats if e.model == arm]
            for name in self.detectors:
                trained = train_detector(mine, name, self.seed, fingerprint=prints.get(arm, ""))
                trained.meta["command"] = self.command_line
                if name in NEEDS_SPREAD:  # the noise its spread was computed under
                    trained.meta["consistency"] = self.consistency([name]).tag
                path = save_detector(trained, self.out)
                h = ", ".join(f"h@{a:g}={b.h:.2f} (n_cal {b.n_cal})"
                              for a, b in trained.bands.items())
                print(f"{arm} {name}: {len(mine)} episodes; {h}; wrote {path}")
        print(f"{len(skipped)} episodes skipped (no policy here or no outcome)")
        return 0


@dataclass
class EvaluateArgs(_Data):
    """Run the splits: per-episode table, score curves, metric tables."""

    splits: list[Split] = field(
        default_factory=lambda: list(SPLITS))
    """unseen_task: leave one task out; within_task: 5 folds stratified by task and outcome;
    unseen_scenario: train on the standard scenario, test on each perturbation"""
    detectors: list[str] = field(default_factory=lambda: list(DEFAULT_DETECTORS))
    """mlp, lstm (probes), mahalanobis, knn, sae (success-only), stac (action consistency
    under observation noise), elapsed_time (the floor)"""
    out: Path = Path("workspace/forecast")  # episodes.csv.gz, curves.npz, metrics*.csv, run.json
    boot: int = 1000  # bootstrap resamples for the ROC-AUC intervals
    curve_splits: list[str] = field(default_factory=lambda: list(SPLITS))
    """splits whose per-step score curves and thresholds go into curves.npz (float16)"""
    curve_detectors: list[str] = field(default_factory=lambda: list(DEFAULT_DETECTORS))
    """detectors whose curves go into curves.npz"""
    merge_with: Path | None = None
    """an earlier episodes.csv.gz (same store and seed): its rows of other detectors or splits
    are kept beside this run's, and its curves.npz's curves of them too (adding a detector or
    a split to a table without running the rest again)"""

    def _earlier(self) -> pd.DataFrame | None:
        """The table to merge with, checked before anything is computed."""
        if self.merge_with is None:
            return None
        if not self.merge_with.is_file():
            raise ConfigError(f"{self.merge_with}: no episode table to merge with")
        old = pd.read_csv(self.merge_with)
        if not old.empty and int(old["seed"].iloc[0]) != self.seed:
            raise ConfigError(f"{self.merge_with} was run with seed {int(old['seed'].iloc[0])},"
                              f" this run with {self.seed}: their folds differ")
        return old

    def _merged(self, old: pd.DataFrame | None, table: pd.DataFrame, curves: dict
                ) -> tuple[pd.DataFrame, dict, list]:
        """The table and curves with the earlier run's rows of the detectors not run now."""
        if old is None:
            return table, curves, []
        redone = old["split"].isin(self.splits) & old["detector"].isin(self.detectors)
        old = old[~redone]
        kept_curves = {}
        old_curves = self.merge_with.parent / "curves.npz"
        if old_curves.is_file():
            with np.load(old_curves, allow_pickle=False) as data:
                kept_curves = {k: data[k] for k in data.files
                               if not (k.split("/")[0] in self.splits
                                       and k.split("/")[1] in self.detectors)}
        merged = pd.concat([old, table], ignore_index=True)
        return merged, {**kept_curves, **curves}, sorted(set(old["detector"]))

    def run(self) -> int:
        if self.plan:
            return self.print_plan(self.detectors, f"splits {', '.join(self.splits)}")
        earlier = self._earlier()
        rows, labels, _, feats, skipped = self.load(self.detectors)
        tables, curves, notes = [], {}, []
        for split in self.splits:
            table, c = evaluate(feats, split, self.detectors, self.seed, notes=notes)
            tables.append(table)
            curves |= c
        table = with_labels(pd.concat(tables, ignore_index=True), labels)
        curves = {k: v.astype(np.float16) for k, v in curves.items()
                  if k.split("/")[0] in self.curve_splits
                  and k.split("/")[1] in self.curve_detectors}
        table, curves, merged = self._merged(earlier, table, curves)
        self.out.mkdir(parents=True, exist_ok=True)
        table.to_csv(self.out / "episodes.csv.gz", index=False)
        np.savez_compressed(self.out / "curves.npz", **curves)
        by_tables = {by: metric_table(table, by, self.boot, self.seed) for by in BY}
        for by, name in METRIC_FILES.items():
            by_tables[by].to_csv(self.out / name, index=False)
        metrics = by_tables["category"]
        run = {"command": self.command_line, "seed": self.seed,
               "store": self.store, "splits": [s for s in SPLITS if s in set(table["split"])],
               "alphas": list(ALPHAS),
               "detectors": [*merged, *(d for d in self.detectors if d not in merged)],
               "episodes": len(feats),
               "merged_from": str(self.merge_with or ""), "merged_detectors": merged,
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
        print(f"wrote {self.out}/episodes.csv.gz, curves.npz, {', '.join(METRIC_FILES.values())}, "
              f"run.json ({len(feats)} episodes, {len(skipped)} skipped)")
        return 0


@dataclass
class ReportArgs:
    """Print the metric table per detector, arm and failure category (or scenario)."""

    table: Path = FIXTURE_TABLE  # episodes.csv.gz written by `tap forecast evaluate`
    split: Split = "unseen_task"
    by: By = "category"
    boot: int = 1000  # bootstrap resamples for the ROC-AUC intervals
    seed: int = 0  # seeds the bootstrap
    versus: str = "elapsed_time"
    """with several training seeds (models named <arm>@seed<N>): the detector each other's
    ROC-AUC is compared with, paired on the same episodes"""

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
        if has_train_seeds(table):
            over = seed_table(table, self.versus, self.boot, self.seed)
            print(f"\n## Over training seeds ({self.split}; intervals: seeds, then episodes; "
                  f"alarms pooled over seeds)\n")
            print(seed_markdown(over))
        return 0


COMMANDS = {"train": TrainArgs, "evaluate": EvaluateArgs, "report": ReportArgs}


def run(argv: Sequence[str], prog: str) -> int:
    """Parse the subcommand and run it."""
    args = parse_subcommand(COMMANDS, argv, prog)
    args.command_line = f"{prog} {shlex.join(argv)}"
    return args.run()
