"""The experiment's phases, each skipping the work whose output exists: collect the data,
train Stage 1 and the policies, select each policy's checkpoint on val, test the selected
ones; and the phase journal (phases.json), which keeps each phase's state and seconds
across runs."""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import replace
from pathlib import Path

import pandas as pd

from tap_core import checkpoint
from tap_core.data.collect import collect_expert, collect_play
from tap_core.data.play import PlayConfig
from tap_core.evaluation.protocol import (
    EXPERT,
    REAL_WORLD_TASKS,
    SIMPLER_TASKS,
    EvalConfig,
)
from tap_core.evaluation.runner import RayExecutor, evaluate
from tap_core.evaluation.tables import seeded_name
from tap_core.experiment import cluster
from tap_core.experiment.config import SEEDED_PHASES, TARGET_TASKS, Experiment, unseeded_name
from tap_core.parallel import process_pool
from tap_core.sim import OTHER_TASKS, SHARED_SCENE
from tap_core.train import TrainConfig, train

JOURNAL_FILE = "phases.json"  # in the run folder: each phase's state and seconds


# ----------------------------------------------------------------------------- data phases
def collect_play_phase(exp: Experiment) -> dict:
    """Random play across every scene, sessions spread over the workers."""
    scale = exp.scale_config
    return collect_play(scale.play_hours, exp.root / "data" / "play", exp.workers,
                        seed=exp.seed, cfg=PlayConfig(p_object=scale.p_object))


def collect_other_tasks(exp: Experiment) -> dict:
    """Task-irrelevant demos: every attempt kept (failed ones too), no instruction, each
    attempt's scene drawn from the train visual pool."""
    scale = exp.scale_config
    return {task: collect_expert(task, scale.other_task_episodes, exp.root / "data" /
                                 "other_task", exp.workers, seed=exp.seed,
                                 noise=scale.expert_noise, source="other_task", visuals="train")
            for task in OTHER_TASKS}


def collect_demos(exp: Experiment) -> dict:
    """Expert demos of the target tasks in the standard scene (Stage 2 / BC data), and with
    --grounding of the shared table's tasks."""
    scale = exp.scale_config
    return {task: collect_expert(
        task, scale.real_world_demos if task in REAL_WORLD_TASKS else scale.simpler_demos,
        exp.root / "data" / "expert", exp.workers, seed=exp.seed + 1, noise=scale.expert_noise)
        for task in exp.demo_tasks}


# ----------------------------------------------------------------------------- training
def _timed_train(cfg: TrainConfig) -> float:
    t0 = time.time()
    train(cfg)
    return round(time.time() - t0, 1)


def train_all(exp: Experiment, plans: dict[str, TrainConfig], workers: int) -> dict[str, str]:
    """Train the plans whose final checkpoint is missing (resuming any interrupted one)."""
    todo = {n: c for n, c in plans.items() if not (Path(c.out) / "final.safetensors").is_file()}
    for cfg in todo.values():
        cfg.resume = (Path(cfg.out) / "resume.json").is_file()
    if exp.ray and todo:  # each run one task, all at once; each resumes where it stopped
        ship = exp.root if cluster.ships(exp.ray, exp.shared_dir) else None
        exp.timings |= {f"train.{n}": s for n, s in
                        cluster.train_on_cluster(todo, exp.train_cpus, ship).items()}
    elif workers < 2 or len(todo) < 2:
        for name, cfg in todo.items():
            exp.timings[f"train.{name}"] = _timed_train(cfg)
    else:
        with process_pool(min(workers, len(todo))) as pool:
            futures = {name: pool.submit(_timed_train, cfg) for name, cfg in todo.items()}
            for name, future in futures.items():
                exp.timings[f"train.{name}"] = future.result()
    return {name: str(Path(cfg.out) / "final.safetensors") for name, cfg in plans.items()}


def _train_in_pairs(exp: Experiment, plans: dict[str, TrainConfig]) -> dict[str, str]:
    """The missing plans two at a time side by side (with 2+ workers), in order; a last lone
    one in this process. Finished plans are skipped, interrupted ones resumed (train_all)."""
    if exp.ray:  # the cluster takes them all at once
        return train_all(exp, plans, workers=exp.workers)
    todo = [n for n, c in plans.items() if not (Path(c.out) / "final.safetensors").is_file()]
    step = 2 if exp.workers >= 2 else 1
    for i in range(0, len(todo), step):
        train_all(exp, {n: plans[n] for n in todo[i:i + step]}, workers=exp.workers)
    return {name: str(Path(cfg.out) / "final.safetensors") for name, cfg in plans.items()}


def train_stage1(exp: Experiment) -> dict[str, str]:
    """Stage 1 in one process; with several training seeds, two seeds' side by side (as the
    policies phase trains), a lone one in one process."""
    if exp.seeded:
        plans = exp.seeded_trains()
        return _train_in_pairs(exp, {n: c for n, c in plans.items()
                                     if unseeded_name(n) == "stage1"})
    return train_all(exp, {"stage1": exp.trains()["stage1"]}, workers=1)


def train_policies(exp: Experiment) -> dict[str, str]:
    """Stage 2 and Standard BC side by side: two single-threaded processes (on 2 cores about
    twice the throughput of one after the other with 2 threads each). With several training
    seeds each seed's pair in turn, each Stage 2 from its own seed's Stage 1."""
    if exp.seeded:
        plans = exp.seeded_trains()
        return _train_in_pairs(exp, {n: c for n, c in plans.items()
                                     if unseeded_name(n) != "stage1"})
    plans = exp.trains()
    return _train_in_pairs(exp, {n: plans[n] for n in exp.policies})


# ----------------------------------------------------------------------------- evaluation
def evaluate_for(exp: Experiment, cfg: EvalConfig) -> pd.DataFrame:
    """`evaluate(cfg)` where the experiment runs: local worker processes, or with --ray one Ray
    task per trial. With a PostgreSQL --store its database is created on first use, and the
    videos and traces still go to the experiment's folder (eval/, as beside results.db). On
    a cluster without --shared-dir the checkpoints go to the trials and their traces and
    videos come back through the object store (cluster.evaluate_shipped)."""
    if exp.store is not None:
        cfg = replace(cfg, video_dir=str(exp.root / "eval"))
        cluster.ensure_database(cfg.store_url)
    if cluster.ships(exp.ray, exp.shared_dir):
        return cluster.evaluate_shipped(cfg)
    return RayExecutor(exp.ray).evaluate(cfg) if exp.ray else evaluate(cfg)


# ----------------------------------------------------------------------------- selection
def candidates(out: Path, steps: int, select_at: tuple[float, ...]) -> dict[int, Path]:
    """step -> checkpoint of a training run in `out` at the `select_at` shares of its `steps`:
    the checkpoint saved at that step, else the nearest saved one below it, else the final one;
    keyed by the step the checkpoint was saved at, each checkpoint once."""
    saved = {int(q.stem.split("-")[1]): q for q in out.glob("step-*.safetensors")}
    found: dict[int, Path] = {}
    for frac in select_at:
        step = max(1, round(frac * steps))
        below = [s for s in saved if s <= step and s < steps]
        at = steps if step >= steps or not below else max(below)
        found[at] = out / "final.safetensors" if at == steps else saved[at]
    return dict(sorted(found.items()))


def select(exp: Experiment, outs: dict[str, Path], steps: int, tag: str = "") -> dict[str, str]:
    """Each run's checkpoint chosen on `val` (mean success over the target tasks, standard
    scene; ties go to the later step), the same rule for every run. The chosen one is copied to
    <out>/selected.safetensors with `selected_on: val` and the evidence in its sidecar."""
    scale = exp.scale_config
    models = {f"{run}@{step}": str(path) for run, out in outs.items()
              for step, path in candidates(out, steps, scale.select_at).items()}
    cfg = EvalConfig(models=models, tasks=list(TARGET_TASKS), scenarios=["standard"],
                     trials=scale.val_trials, workers=exp.workers, split="val",
                     store_url=exp.store_url("-".join(filter(None, ("val", tag)))))
    rates = evaluate_for(exp, cfg).groupby("model")["success"].mean()
    chosen = {}
    for run, out in outs.items():
        scores = {int(m.split("@")[1]): float(rates.get(m, float("nan"))) for m in models
                  if m.split("@")[0] == run}
        step = max(scores, key=lambda k: (scores[k], k))
        meta = checkpoint.read_sidecar(models[f"{run}@{step}"])
        shutil.copy2(models[f"{run}@{step}"], out / "selected.safetensors")
        meta.update(selected_on="val", selection={
            "split": "val", "step": step, "val_success_by_step": scores,
            "trials_per_task": scale.val_trials, "tasks": list(TARGET_TASKS)})
        (out / "selected.json").write_text(json.dumps(meta, indent=1))
        chosen[run] = str(out / "selected.safetensors")
    pd.DataFrame(rates).to_csv(exp.root / f"selection{'-' + tag if tag else ''}.csv")
    return chosen


def select_checkpoints(exp: Experiment) -> dict[str, str]:
    """Stage 2's and Standard BC's checkpoints, chosen on val by `select`; with several
    training seeds each seed's by the same rule on the same val seeds (val rows in
    results-val-seed<N>.db, selection-seed<N>.csv), keyed <run>@seed<N>."""
    steps = exp.scale_config.stage2_steps
    if not exp.seeded:
        return select(exp, {run: Path(exp.trains()[run].out) for run in exp.policies}, steps)
    chosen = {}
    for seed in exp.train_seeds:
        outs = {run: Path(exp.trains(seed)[run].out) for run in exp.policies}
        picked = select(exp, outs, steps, f"seed{seed}")
        chosen |= {seeded_name(run, seed): path for run, path in picked.items()}
    return chosen


# ----------------------------------------------------------------------------- test
def tested_models(exp: Experiment, paths: dict[str, str]) -> dict[str, str]:
    """Results-store name -> checkpoint of what the test phase evaluates: tap_stage2 and
    standard_bc (with several training seeds tap_stage2@seed<N>, ... for each seed), and the
    expert once."""
    if not exp.seeded:
        return {name: paths[run] for run, name in exp.policies.items()} | {EXPERT: EXPERT}
    return {seeded_name(name, seed): paths[seeded_name(run, seed)]
            for seed in exp.train_seeds for run, name in exp.policies.items()} | {EXPERT: EXPERT}


def evaluate_real_world(exp: Experiment, models: dict[str, str], store: str,
                        overrides: dict[str, dict] | None = None,
                        trials: int | None = None) -> pd.DataFrame:
    """The real-world tasks on test seeds into results-<store>.db (results.db for test): the
    protocol's scenarios, or the grid points of `overrides`."""
    scale = exp.scale_config
    return evaluate_for(exp, EvalConfig(models=models, tasks=list(REAL_WORLD_TASKS),
                               scenarios=list(overrides or scale.scenarios),
                               overrides=overrides or {},
                               trials=trials or scale.real_world_trials, workers=exp.workers,
                               split="test", store_url=exp.store_url(store)))


def evaluate_models(exp: Experiment, paths: dict[str, str]) -> pd.DataFrame:
    """The real-world protocol (2 tasks x scenarios x trials) and the SIMPLER four, on `test`
    seeds, with the checkpoints `select` chose on `val` (every training seed's on the same
    seeds)."""
    models = tested_models(exp, paths)
    simpler = EvalConfig(models=models, tasks=list(SIMPLER_TASKS), scenarios=["standard"],
                         trials=exp.scale_config.simpler_trials, workers=exp.workers,
                         split="test", store_url=exp.store_url("test"))
    parts = [evaluate_real_world(exp, models, "test"), evaluate_for(exp, simpler)]
    if exp.grounding:
        parts.append(evaluate_for(exp, replace(simpler, tasks=list(SHARED_SCENE))))
    df = pd.concat(parts)
    return df.drop_duplicates(["uid", "model"]).reset_index(drop=True)


# ----------------------------------------------------------------------------- journal
def read_journal(exp: Experiment) -> dict:
    """phases.json: each phase's seconds, whether it finished and, with several training
    seeds, the seeds (and models) it has finished; {} before the first phase."""
    path = exp.root / JOURNAL_FILE
    return json.loads(path.read_text()) if path.is_file() else {}


def run_phase(exp: Experiment, name: str, fn, *args):
    """Run one phase, adding its seconds to phases.json, also when it is interrupted (so the
    seconds of every run add up; `done` only once it finished). With several training seeds
    a finished seeded phase also records the seeds it has finished (`train_seeds`), so a run
    with more seeds is priced and resumed for the new ones."""
    journal = read_journal(exp)
    entry = journal.setdefault(name, {"seconds": 0.0, "done": False})
    t = time.time()
    try:
        result = fn(exp, *args)
        entry["done"] = True
        if exp.seeded and name in SEEDED_PHASES:
            entry["train_seeds"] = sorted(set(entry.get("train_seeds", []))
                                          | set(exp.train_seeds))
        if exp.seeded and name == "test":  # what was tested, so an arm added later is priced
            entry["models"] = sorted(set(entry.get("models", [])) | set(exp.seeded_arms()))
        return result
    finally:
        entry["seconds"] = round(entry["seconds"] + time.time() - t, 1)
        exp.timings[name] = entry["seconds"]
        (exp.root / JOURNAL_FILE).write_text(json.dumps(journal, indent=1))
