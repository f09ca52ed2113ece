"""`tap experiment`: the TAP experiment end to end, from nothing.

collect random play + other-task demos (task-agnostic, no instruction) ->
collect expert demos of the target tasks -> Stage 1 (inverse dynamics) ->
Stage 2 from it, and Standard BC from scratch on identical data and steps ->
evaluate with the paper's protocol. Every phase skips the work whose output
exists, so an interrupted experiment resumes. `--export-fixtures` copies what
the workbench pages need into fixtures/.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from tap_core.errors import ConfigError
from tap_core.evaluation.protocol import (
    EXPERT,
    PAPER_SCENARIOS,
    REAL_WORLD_TASKS,
    SIMPLER_TASKS,
    EvalConfig,
)
from tap_core.evaluation.runner import evaluate
from tap_core.evaluation.tables import format_tables, real_world_table, simpler_table
from tap_core.model import Stage
from tap_core.parallel import process_pool
from tap_core.train import TrainConfig, train

TARGET_TASKS = tuple(dict.fromkeys(REAL_WORLD_TASKS + SIMPLER_TASKS))


OTHER_TASKS = ("push_pumpkin_right", "lift_block", "put_carrot_in_basket")


@dataclass
class Scale:
    """How much of everything one experiment uses."""

    play_hours: float  # robot-hours of random play (the paper: 30)
    other_task_episodes: int  # demos per task-irrelevant task (stored without instruction)
    real_world_demos: int  # expert demos per real-world task (the paper: 200)
    simpler_demos: int  # expert demos per other SIMPLER task
    stage1_steps: int  # Stage 1 optimiser steps
    stage2_steps: int  # Stage 2 and Standard BC optimiser steps (identical)
    real_world_trials: int  # trials per scenario per real-world task (the paper: 20)
    simpler_trials: int  # trials per SIMPLER task (SIMPLER: 24 layouts)
    scenarios: tuple[str, ...] = PAPER_SCENARIOS  # the real-world protocol's scenarios
    expert_noise: float = 0.3  # teleoperator-like jitter of the expert demos
    eval_every: int = 1000  # checkpoint / validation interval
    batch_size: int = 64  # training batch
    augment: bool = True  # random shift + colour jitter in all three stages (Stage 1 gives


SCALES = {
    "smoke": Scale(play_hours=0.01, other_task_episodes=1, real_world_demos=3, simpler_demos=1,
                   stage1_steps=20, stage2_steps=20, real_world_trials=1, simpler_trials=1,
                   scenarios=("standard", "viewpoint"), eval_every=10, batch_size=8),
    "default": Scale(play_hours=0.5, other_task_episodes=40, real_world_demos=200,
                     simpler_demos=60, stage1_steps=4000, stage2_steps=20000,
                     real_world_trials=20, simpler_trials=24),
}


@dataclass
class Experiment:
    """One experiment run into `out`."""

    scale: Literal[tuple(SCALES)] = "smoke"  # a SCALES name
    out: str = "runs/experiment"  # output folder
    workers: int = 2  # processes for collection and evaluation
    seed: int = 0  # seeds data, training and evaluation
    timings: tyro.conf.Suppress[dict[str, float]] = field(default_factory=dict)
    """seconds per phase, filled in by run()"""

    def __post_init__(self) -> None:
        if self.scale not in SCALES:
            raise ConfigError(f"scale must be one of {sorted(SCALES)}, got {self.scale!r}")

    @property
    def s(self) -> Scale:
        return SCALES[self.scale]

    @property
    def root(self) -> Path:
        return Path(self.out)


# ----------------------------------------------------------------------------- phases
def collect_data(exp: Experiment) -> dict:
    """Random play, other-task demos (no instruction) and target-task expert demos."""
    from tap_core.data.collect import collect_expert, collect_play

    data = exp.root / "data"
    summary = {"play": collect_play(exp.s.play_hours, data / "play", exp.workers, seed=exp.seed)}
    for task in OTHER_TASKS:
        summary[f"other_task/{task}"] = collect_expert(
            task, exp.s.other_task_episodes, data / "other_task", exp.workers, seed=exp.seed,
            noise=exp.s.expert_noise, source="other_task")
    for task in TARGET_TASKS:
        n = exp.s.real_world_demos if task in REAL_WORLD_TASKS else exp.s.simpler_demos
        summary[f"expert/{task}"] = collect_expert(
            task, n, data / "expert", exp.workers, seed=exp.seed + 1, noise=exp.s.expert_noise)
    return summary


def train_models(exp: Experiment) -> dict[str, str]:
    """Stage 1 -> Stage 2, and Standard BC on identical Stage 2 data and steps.

    Stage 2 and Standard BC do not depend on each other: with 2 or more workers they
    train side by side in two single-threaded processes (on 2 cores about twice the
    throughput of one after the other with 2 threads each)."""
    data, runs = exp.root / "data", exp.root / "runs"
    common = dict(seed=exp.seed, eval_every=exp.s.eval_every, batch_size=exp.s.batch_size)
    stage1 = TrainConfig(stage=Stage.INVERSE_DYNAMICS, out=str(runs / "stage1"),
                         data=[str(data / "play"), str(data / "other_task")],
                         steps=exp.s.stage1_steps, augment=exp.s.augment, **common)
    policy = dict(data=[str(data / "expert")], steps=exp.s.stage2_steps, augment=exp.s.augment,
                  **common)
    stage2 = TrainConfig(stage=Stage.BEHAVIOR_CLONING, out=str(runs / "stage2"),
                         init_from=str(runs / "stage1" / "final.safetensors"), **policy)
    bc = TrainConfig(stage=Stage.BEHAVIOR_CLONING, out=str(runs / "bc"), **policy)
    _train_all(exp, {"stage1": stage1}, workers=1)
    _train_all(exp, {"stage2": stage2, "bc": bc}, workers=exp.workers)
    return {name: str(Path(cfg.out) / "final.safetensors")
            for name, cfg in (("stage1", stage1), ("stage2", stage2), ("bc", bc))}


def _train_all(exp: Experiment, plans: dict[str, TrainConfig], workers: int) -> None:
    """Train the plans whose final checkpoint is missing (resuming any interrupted one)."""
    todo = {n: c for n, c in plans.items() if not (Path(c.out) / "final.safetensors").is_file()}
    for cfg in todo.values():
        cfg.resume = (Path(cfg.out) / "resume.json").is_file()
    if workers < 2 or len(todo) < 2:
        for name, cfg in todo.items():
            exp.timings[f"train.{name}"] = _timed_train(cfg)
        return
    with process_pool(min(workers, len(todo))) as pool:
        futures = {name: pool.submit(_timed_train, cfg) for name, cfg in todo.items()}
        for name, future in futures.items():
            exp.timings[f"train.{name}"] = future.result()


def _timed_train(cfg: TrainConfig) -> float:
    t0 = time.time()
    train(cfg)
    return round(time.time() - t0, 1)


def evaluate_models(exp: Experiment, paths: dict[str, str]):
    """The real-world protocol (2 tasks x scenarios x trials) and the SIMPLER four."""
    store = f"sqlite:///{(exp.root / 'results.db').resolve()}"
    models = {"tap_stage2": paths["stage2"], "standard_bc": paths["bc"], EXPERT: EXPERT}
    real = EvalConfig(models=models, tasks=list(REAL_WORLD_TASKS),
                      scenarios=list(exp.s.scenarios), trials=exp.s.real_world_trials,
                      workers=exp.workers, seed=1000 + exp.seed, store_url=store)
    simpler = EvalConfig(models=models, tasks=list(SIMPLER_TASKS), scenarios=["standard"],
                         trials=exp.s.simpler_trials, workers=exp.workers,
                         seed=1000 + exp.seed, store_url=store)
    df_real = evaluate(real)
    df_sim = evaluate(simpler)
    import pandas as pd

    return pd.concat([df_real, df_sim]).drop_duplicates("uid").reset_index(drop=True)


def run(exp: Experiment) -> dict:
    """All phases; writes experiment.json with timings, data sizes and the tables."""
    t0 = time.time()
    exp.root.mkdir(parents=True, exist_ok=True)
    report: dict = {"scale": exp.scale, "scale_config": asdict(exp.s), "seed": exp.seed,
                    "workers": exp.workers}
    t = time.time()
    report["data"] = collect_data(exp)
    exp.timings["collect"] = round(time.time() - t, 1)
    report["checkpoints"] = train_models(exp)
    t = time.time()
    df = evaluate_models(exp, report["checkpoints"])
    exp.timings["evaluate"] = round(time.time() - t, 1)
    exp.timings["total"] = round(time.time() - t0, 1)
    report["timings_s"] = exp.timings
    report["simpler_table"] = simpler_table(df).round(2).to_dict(orient="records")
    report["real_world_table"] = real_world_table(df).round(2).to_dict(orient="records")
    (exp.root / "experiment.json").write_text(json.dumps(report, indent=1, default=str))
    print(format_tables(df))
    print(f"[experiment] total {exp.timings['total'] / 60:.1f} min; report in "
          f"{exp.root / 'experiment.json'}")
    return report


# ----------------------------------------------------------------------------- fixtures
FIXTURE_CHECKPOINTS = ("stage1", "stage2", "bc")  # runs/<name>/final -> checkpoints/<name>


FIXTURE_MODELS = {"tap_stage2": "checkpoints/stage2.safetensors",
                  "standard_bc": "checkpoints/bc.safetensors"}


def export_results(root: Path, dest: Path) -> None:
    """The results store (checkpoint paths made relative to `dest`, journal mode DELETE so a
    reader creates no -wal file) and its videos and traces, from a run folder into `dest`."""
    import sqlite3

    db = dest / "results.db"
    src = sqlite3.connect(root / "results.db")
    db.unlink(missing_ok=True)
    src.execute("VACUUM INTO ?", (str(db),))
    src.close()
    con = sqlite3.connect(db)
    for model, path in FIXTURE_MODELS.items():
        con.execute("UPDATE episodes SET checkpoint = ? WHERE model = ?", (path, model))
    con.commit()
    con.execute("PRAGMA journal_mode=DELETE")
    con.close()
    shutil.rmtree(dest / "eval", ignore_errors=True)
    shutil.copytree(root / "eval", dest / "eval")


def export_fixtures(exp: Experiment, dest: Path, episodes_per_source: int = 1) -> None:
    """Copy checkpoints, the results store with its videos and traces, a few episodes of
    each data source and the report into `dest` (what the pages show out of the box)."""

    from tap_core import checkpoint
    from tap_core.data.episode import list_episodes, read_meta

    dest.mkdir(parents=True, exist_ok=True)
    for name in FIXTURE_CHECKPOINTS:
        weights, sidecar = checkpoint.paths(exp.root / "runs" / name / "final")
        (dest / "checkpoints").mkdir(exist_ok=True)
        shutil.copy2(weights, dest / "checkpoints" / f"{name}.safetensors")
        shutil.copy2(sidecar, dest / "checkpoints" / f"{name}.json")
    export_results(exp.root, dest)
    samples = dest / "datasets" / "samples"  # a dataset root: samples/episodes/<name>
    shutil.rmtree(samples, ignore_errors=True)
    picked: dict[str, int] = {}
    for ep in list_episodes(exp.root / "data"):
        meta = read_meta(ep)
        key = meta["source"] if meta["source"] != "expert" else f"expert/{meta['task']}"
        if key.startswith("expert/") and meta["task"] not in REAL_WORLD_TASKS:
            continue
        if picked.get(key, 0) < episodes_per_source:
            picked[key] = picked.get(key, 0) + 1
            shutil.copytree(ep, samples / "episodes" / ep.name)
    shutil.copy2(exp.root / "experiment.json", dest / "experiment.json")
    print(f"[experiment] fixtures exported to {dest}: {sorted(picked)}")
