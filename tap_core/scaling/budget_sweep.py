"""`tap sweep`: the project's own Stage 1 x Stage 2 sweep, in the layout of the paper's appendix.

One Stage 1 (inverse dynamics) run saves checkpoints at the listed Stage 1 budgets; from each
of them one Stage 2 (behaviour cloning) run saves checkpoints at the listed Stage 2 budgets;
Standard BC (Stage 2 from scratch) is the Stage 1 = 0 row. Every cell is evaluated on the sim
tasks and the grid is written as a CSV with the paper's sweep columns (percent), the trial
counts and a Wilson 95% interval per cell and metric, which `tap_core.analysis.scaling` reads.

Cells taken along one run share its learning-rate schedule (a 20k checkpoint of a 100k cosine
run is not a 20k run); the Stage 1 axis is built that way by design, the Stage 2 axis the same
way to keep the cost at one Stage 2 run per Stage 1 budget.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import pandas as pd
import tyro

from tap_core import train as training
from tap_core.errors import AnalysisError, CheckpointError, ConfigError
from tap_core.evaluation.protocol import EvalConfig
from tap_core.evaluation.runner import evaluate
from tap_core.evaluation.tables import wilson
from tap_core.model import Stage
from tap_core.scaling.table import (
    INTERVAL_SUFFIXES,
    KEY_COLUMNS,
    STAGE1,
    STAGE2,
    SWEEPS_DIR,
    TRIAL_COLUMNS,
    metric_columns,
    validate_sweep,
)
from tap_core.sim import SCENARIOS, TASKS
from tap_core.workspace import workspace_dir

# SIMPLER's four WidowX tasks and the column prefix the paper's tables give each
SIMPLER_TASKS = {
    "put_spoon_on_towel": "spoon",
    "put_carrot_on_plate": "carrot",
    "stack_green_on_yellow": "blocks",
    "put_eggplant_in_basket": "eggplant",
}


# columns evaluate() must return, one row per episode
EPISODE_COLUMNS = ("checkpoint", "task", "partial", "success")


@dataclass
class SweepConfig:
    """One Stage 1 x Stage 2 sweep: budgets, data, evaluation protocol, where to write."""

    stage1_steps: list[int]  # Stage 1 budgets (> 0); Standard BC (0) is always added as a row
    stage2_steps: list[int]  # Stage 2 budgets (> 0)
    data_play: list[Path]  # Stage 1 data: random play and other-task demos (no instruction)
    data_expert: list[Path]  # Stage 2 data: expert demos of the target tasks
    out: Path  # folder for the training runs and the evaluation store
    trials: int = 24  # evaluation episodes per task per cell (the paper's SIMPLER: 24)
    tasks: list[str] = field(default_factory=lambda: list(SIMPLER_TASKS))  # sim tasks evaluated
    scenario: str = "standard"  # perturbation preset of the evaluation
    split: Literal["val", "test"] | None = "test"
    """evaluation seeds: test (reported numbers, the default), val (choices), unset: the old
    unsplit seeds 1000 + i"""
    workers: int = 1  # evaluation processes
    seed: int = 0  # training seed of every run
    csv: Path | None = None  # grid CSV; default <workspace>/sweeps/<out folder name>.csv
    keep_videos: Literal["none", "failures", "all"] = "none"
    """evaluation videos to keep: none | failures | all (a sweep evaluates many cells)"""
    train_options: tyro.conf.Suppress[dict] = field(default_factory=dict)
    """other TrainConfig fields (lr, model, ...); on the command line --set KEY=VALUE"""

    def __post_init__(self) -> None:
        for name in ("stage1_steps", "stage2_steps"):
            steps = [int(s) for s in getattr(self, name)]
            if name == "stage1_steps":
                steps = [s for s in steps if s != 0]  # 0 means Standard BC, added anyway
            if not steps and name == "stage2_steps":
                raise ConfigError("stage2_steps is empty; give at least one Stage 2 budget")
            if any(s < 0 for s in steps):
                raise ConfigError(f"{name} must be positive step counts, got {steps}")
            setattr(self, name, sorted(set(steps)))
        for name, value in (("trials", self.trials), ("workers", self.workers)):
            if int(value) < 1:
                raise ConfigError(f"{name} must be >= 1, got {value}")
        if self.keep_videos not in ("none", "failures", "all"):
            raise ConfigError(
                f"keep_videos must be none, failures or all, got {self.keep_videos!r}"
            )
        if not self.tasks:
            raise ConfigError("tasks is empty; name at least one sim task")
        if not self.data_play and self.stage1_steps:
            raise ConfigError("data_play is empty; Stage 1 needs play or other-task data")
        if not self.data_expert:
            raise ConfigError("data_expert is empty; Stage 2 needs expert demos")
        self.out = Path(self.out)
        if self.csv is None:
            self.csv = workspace_dir() / SWEEPS_DIR / f"{self.out.resolve().name}.csv"
        self.csv = Path(self.csv)
        reserved = {"stage", "data", "out", "steps", "eval_every", "init_from"}
        if reserved & set(self.train_options):
            raise ConfigError(
                f"train_options may not set {sorted(reserved & set(self.train_options))}: "
                "the sweep sets them per run"
            )
        self.data_play = [Path(p) for p in self.data_play]
        self.data_expert = [Path(p) for p in self.data_expert]


def task_prefix(task: str) -> str:
    """Column prefix of a task: the paper's short name for SIMPLER tasks, else the task name."""
    return SIMPLER_TASKS.get(task, task)


def _cell_counts(episodes: pd.DataFrame, tasks: list[str]) -> dict[str, tuple[float, float, int]]:
    """task -> (partial count, entire count, episodes) for one cell's episode rows."""
    counts = {}
    for task in tasks:
        rows = episodes[episodes["task"] == task]
        if rows.empty:
            raise AnalysisError(f"evaluation returned no episodes of task {task!r} for a cell")
        partial = rows["partial"].astype(bool)
        counts[task] = (float(partial.sum()), float(rows["success"].astype(bool).sum()), len(rows))
    return counts


def cell_row(stage1: int, stage2: int, episodes: pd.DataFrame, tasks: list[str]) -> dict:
    """One CSV row: the paper's columns in percent, trial counts and Wilson bounds.

    Avg-P / Avg-E are the means of the task columns (the paper's definition); their bounds pool
    the tasks' episodes. Avg-All's bound counts each episode once (its Partial and Entire
    outcomes are not independent), so it is wider than a pooled 8-column bound would be."""
    counts = _cell_counts(episodes, tasks)
    row: dict[str, float] = {STAGE1: stage1 / 1000, STAGE2: stage2 / 1000}
    bounds: dict[str, tuple[float, float]] = {}
    for task, (p, e, n) in counts.items():
        prefix = task_prefix(task)
        row[f"{prefix}_partial"], row[f"{prefix}_entire"] = 100 * p / n, 100 * e / n
        bounds[f"{prefix}_partial"], bounds[f"{prefix}_entire"] = (
            wilson(p, n),
            wilson(e, n),
        )
    n_all = sum(n for _, _, n in counts.values())
    p_all = sum(p for p, _, _ in counts.values())
    e_all = sum(e for _, e, _ in counts.values())
    row["avg_partial"] = sum(100 * p / n for p, _, n in counts.values()) / len(counts)
    row["avg_entire"] = sum(100 * e / n for _, e, n in counts.values()) / len(counts)
    row["avg_all"] = (row["avg_partial"] + row["avg_entire"]) / 2
    bounds["avg_partial"] = wilson(p_all, n_all)
    bounds["avg_entire"] = wilson(e_all, n_all)
    bounds["avg_all"] = wilson((p_all + e_all) / 2, n_all)
    row["trials_per_task"] = min(n for _, _, n in counts.values())
    row["episodes"] = n_all
    for metric, (lo, hi) in bounds.items():
        row[f"{metric}_lo"], row[f"{metric}_hi"] = lo, hi
    return row


def build_grid(
    episodes: pd.DataFrame, cells: dict[str, tuple[int, int]], tasks: list[str]
) -> pd.DataFrame:
    """The sweep table from per-episode evaluation rows; `cells` maps checkpoint -> (s1, s2)."""
    missing = [c for c in EPISODE_COLUMNS if c not in episodes.columns]
    if missing:
        raise AnalysisError(
            f"evaluation rows lack column(s) {missing}; they have {list(episodes.columns)}"
        )
    key = episodes["checkpoint"].map(lambda p: str(Path(p).resolve()))
    rows = []
    for ckpt, (s1, s2) in cells.items():
        mine = episodes[key == str(Path(ckpt).resolve())]
        if mine.empty:
            raise AnalysisError(f"evaluation returned no episodes for checkpoint {ckpt}")
        rows.append(cell_row(s1, s2, mine, tasks))
    table = pd.DataFrame(rows)
    metrics = metric_columns(table)
    order = [*KEY_COLUMNS, *metrics, *TRIAL_COLUMNS]
    order += [f"{m}{s}" for m in metrics for s in INTERVAL_SUFFIXES]
    return validate_sweep(table[order], name="own sweep")


def write_grid(table: pd.DataFrame, path: Path, provenance: dict) -> Path:
    """Write the grid CSV (and a `.json` provenance beside it) atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    table = table.copy()
    for col in TRIAL_COLUMNS:
        table[col] = table[col].astype(int)
    rates = [c for c in table.columns if c not in (*KEY_COLUMNS, *TRIAL_COLUMNS)]
    table[rates] = table[rates].round(2)  # percent to two decimals, as the paper prints
    table.to_csv(tmp, index=False)
    os.replace(tmp, path)
    path.with_suffix(".json").write_text(json.dumps(provenance, indent=1, default=str))
    return path


def _train(**kwargs) -> Path:
    return training.train(training.TrainConfig(**kwargs))


def cell_model_name(ckpt: str) -> str:
    """The results-store model name of a cell's checkpoint (`<run>-<checkpoint stem>`)."""
    path = Path(ckpt)
    return f"{path.parent.name}-{path.stem}"


def _evaluate(checkpoints: list[str], **kwargs) -> pd.DataFrame:
    """tap_core.analysis.evaluate over every cell's checkpoint, one model name per cell."""
    models = {cell_model_name(c): c for c in checkpoints}
    return evaluate(EvalConfig(models=models, **kwargs))


def checkpoint_at(run: Path, step: int, final_step: int) -> Path:
    """The checkpoint a run saved at `step` (its final one when step is the last)."""
    candidate = run / f"step-{step:08d}.safetensors"
    if candidate.is_file():
        return candidate
    if step == final_step and (run / "final.safetensors").is_file():
        return run / "final.safetensors"
    raise CheckpointError(f"run {run} saved no checkpoint at step {step} (looked for {candidate})")


def _run(
    train: Callable[..., Path], cfg: SweepConfig, name: str, steps: list[int], **kw
) -> dict[int, Path]:
    """One training run saving at each of `steps`: skipped when those checkpoints exist,
    resumed when an interrupted run left its resume state."""
    run = cfg.out / name
    try:
        return {s: checkpoint_at(run, s, steps[-1]) for s in steps}
    except CheckpointError:
        pass
    every = math.gcd(*steps)  # the trainer checkpoints every `eval_every` steps
    print(f"[sweep] training {name}: {steps[-1]} steps, checkpoint every {every}", flush=True)
    options = {"seed": cfg.seed, **cfg.train_options}
    if (run / "resume.safetensors").is_file():
        options["resume"] = True  # an interrupted run continues where it stopped
    train(steps=steps[-1], out=str(run), eval_every=every, **options, **kw)
    return {s: checkpoint_at(run, s, steps[-1]) for s in steps}


def train_cells(
    cfg: SweepConfig, train: Callable[..., Path] = _train
) -> dict[str, tuple[int, int]]:
    """Train the Stage 1 run and one Stage 2 run per Stage 1 budget (plus Standard BC);
    returns checkpoint path -> (Stage 1 steps, Stage 2 steps) for every cell."""
    stage1 = {0: None}
    if cfg.stage1_steps:
        stage1 |= _run(
            train,
            cfg,
            "stage1",
            cfg.stage1_steps,
            stage=Stage.INVERSE_DYNAMICS,
            data=[str(p) for p in cfg.data_play],
        )
    cells: dict[str, tuple[int, int]] = {}
    for s1, init in stage1.items():
        name = "standard_bc" if s1 == 0 else f"stage2-from-{s1:08d}"
        ckpts = _run(
            train,
            cfg,
            name,
            cfg.stage2_steps,
            stage=Stage.BEHAVIOR_CLONING,
            data=[str(p) for p in cfg.data_expert],
            init_from=None if init is None else str(init),
        )
        cells |= {str(path): (s1, s2) for s2, path in ckpts.items()}
    return cells


def run_sweep(
    cfg: SweepConfig,
    train: Callable[..., Path] = _train,
    evaluate: Callable[..., pd.DataFrame] = _evaluate,
) -> pd.DataFrame:
    """Train, evaluate and write the grid CSV; returns the grid as `scaling` reads it."""
    t0 = time.perf_counter()
    cells = train_cells(cfg, train)
    t_train = time.perf_counter() - t0
    episodes = evaluate(
        checkpoints=list(cells),
        tasks=list(cfg.tasks),
        scenarios=[cfg.scenario],
        trials=cfg.trials,
        split=cfg.split,
        workers=cfg.workers,
        store_url=f"sqlite:///{(cfg.out / 'results.db').resolve()}",
        keep_videos=cfg.keep_videos,
    )
    table = build_grid(episodes, cells, list(cfg.tasks))
    provenance = {
        "config": asdict(cfg),
        "cells": {ckpt: list(cell) for ckpt, cell in cells.items()},
        "train_wall_s": round(t_train, 1),
        "total_wall_s": round(time.perf_counter() - t0, 1),
    }
    write_grid(table, cfg.csv, provenance)
    return table


def check_protocol(cfg: SweepConfig) -> None:
    """Refuse tasks and a scenario the simulator does not know (names what it has)."""
    unknown = [t for t in cfg.tasks if t not in TASKS]
    if unknown:
        raise ConfigError(f"unknown task(s) {unknown}; the sim has {sorted(TASKS)}")
    if cfg.scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario {cfg.scenario!r}; the sim has {sorted(SCENARIOS)}")
