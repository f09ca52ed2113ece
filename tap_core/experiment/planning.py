"""`tap experiment --plan`: this machine's rates, measured on a few steps of each kind of
work, and what every phase will cost from them (and what of it already exists) before
anything runs."""

from __future__ import annotations

import json
import math
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

from tap_core.data.collect import collect_expert, collect_play
from tap_core.data.episode import list_episodes
from tap_core.data.play import PlayConfig
from tap_core.evaluation.protocol import REAL_WORLD_TASKS, SIMPLER_TASKS, Job
from tap_core.evaluation.rollout import run_job
from tap_core.evaluation.tables import seeded_name
from tap_core.experiment.config import (
    POLICY_MODELS,
    TARGET_TASKS,
    Experiment,
    unseeded_name,
)
from tap_core.experiment.phases import read_journal
from tap_core.model import Stage
from tap_core.parallel import process_pool
from tap_core.resume import resumed_step
from tap_core.sim import OTHER_TASKS, SHARED_SCENE
from tap_core.train import TrainConfig, train


@dataclass
class PhaseCost:
    """What one phase does and what it will cost on this machine."""

    phase: str
    work: str
    minutes: float  # estimate for the work still missing
    state: str  # what of it exists already
    cluster_minutes: float | None = None  # the same on the cluster (--plan --ray)


def _step_seconds(exp: Experiment, stage: Stage, data: Path, out: Path) -> float:
    """Seconds per training step in steady state (the second of two 6-step windows: without
    setup and the first step's warm-up). Stage 1 runs phi on two frames per sample."""
    cfg = exp.scale_config.train_config(stage=stage, out=str(out), data=[str(data)], steps=12,
                                        eval_every=6, seed=exp.seed, val_fraction=0.0)
    train(cfg, progress=False)
    last = (out / "metrics.jsonl").read_text().splitlines()[-1]
    return cfg.batch_size / json.loads(last)["samples_per_s"]


def _pair_step_seconds(exp: Experiment, stage: Stage, data: Path, out: Path) -> float:
    """Seconds per training step of one of two single-threaded trainings run side by side
    (in <out>0 and <out>1)."""
    with process_pool(2) as pool:
        futures = [pool.submit(_step_seconds, exp, stage, data, out.with_name(f"{out.name}{i}"))
                   for i in range(2)]
        return sum(f.result() for f in futures) / 2


def _play_rates(exp: Experiment, out: Path) -> tuple[float, float]:
    """Robot-seconds of play per wall-second within a session, and the seconds of a session's
    setup (its scene, renderer and object reset), as the play phase runs them: a 1-episode and
    a 3-episode session timed after a first 1-episode session has paid the process's one-time
    costs (imports, the pose library). The 3-episode session is left in `out`."""
    cfg = PlayConfig(p_object=exp.scale_config.p_object)
    walls = []
    for folder, n in ((out.with_name("play_warm"), 1), (out.with_name("play_one"), 1), (out, 3)):
        t = time.perf_counter()
        collect_play((n - 0.5) * cfg.episode_seconds / 3600, folder, 1, seed=exp.seed, cfg=cfg)
        walls.append(time.perf_counter() - t)
    per_episode = max((walls[2] - walls[1]) / 2, 1e-9)
    return cfg.episode_seconds / per_episode, max(0.0, walls[1] - per_episode)


def _expert_episode_s(exp: Experiment, out: Path) -> float:
    """Seconds per expert attempt in a worker whose scene is built (the data phases' workers
    keep theirs): two attempts timed after a first one."""
    collect_expert("put_carrot_on_plate", 1, out, 1, seed=exp.seed)
    t = time.perf_counter()
    done = collect_expert("put_carrot_on_plate", 3, out, 1, seed=exp.seed)
    return (time.perf_counter() - t) / max(1, done["attempted"])


def _eval_episode_s(checkpoint: Path, out: Path) -> float:
    """Seconds per evaluation trial of `checkpoint` (a Stage 2 / BC policy) as the select and
    test phases run one: the task's whole horizon, the trace, and the video of a failure; two
    trials timed after a first one has loaded the policy and built the scene."""
    walls = []
    for trial in range(3):
        job = Job(model="plan", checkpoint=str(checkpoint), task=TARGET_TASKS[0],
                  scenario="standard", trial=trial, seed=trial, perturbation={},
                  uid=f"plan{trial}")
        t = time.perf_counter()
        run_job(job, str(out), "failures")
        walls.append(time.perf_counter() - t)
    return sum(walls[1:]) / 2


def measure_rates(exp: Experiment) -> dict[str, float]:
    """This machine's rates, measured on a few units of each kind of work in a scratch folder,
    each as its phase runs it: robot-seconds of play per wall-second within a session and
    seconds per session's setup; wall seconds per expert attempt and per evaluation trial; per
    Stage 1 step (one process, as its phase trains) and per Stage 2 / BC step as the policies
    phase trains them: with 2 workers, two single-threaded processes side by side (a step of
    one of them); with 1, one process after the other. With several training seeds and 2
    workers also a Stage 1 step of two side by side (`stage1_pair_step_s`), as the stage1
    phase then trains them."""
    with tempfile.TemporaryDirectory(prefix="tap-plan-") as tmp:
        tmp = Path(tmp)
        play_rate, session_s = _play_rates(exp, tmp / "play")
        episode_s = _expert_episode_s(exp, tmp / "expert")
        stage1_s = _step_seconds(exp, Stage.INVERSE_DYNAMICS, tmp / "play", tmp / "stage1")
        if min(exp.workers, 2) < 2:
            train_s = _step_seconds(exp, Stage.BEHAVIOR_CLONING, tmp / "expert", tmp / "bc")
            policy = tmp / "bc" / "final.safetensors"
        else:  # what the policies phase runs: two single-threaded trainings at once
            train_s = _pair_step_seconds(exp, Stage.BEHAVIOR_CLONING, tmp / "expert",
                                         tmp / "bc")
            policy = tmp / "bc0" / "final.safetensors"
        rates = {"play_robot_s_per_s": play_rate, "play_session_s": session_s,
                 "episode_s": episode_s, "eval_episode_s": _eval_episode_s(policy, tmp / "eval"),
                 "stage1_step_s": stage1_s, "train_step_s": train_s}
        if exp.seeded and len(exp.train_seeds) > 1 and exp.workers >= 2:
            rates["stage1_pair_step_s"] = _pair_step_seconds(
                exp, Stage.INVERSE_DYNAMICS, tmp / "play", tmp / "stage1_")
    return rates


def steps_left(cfg: TrainConfig) -> int:
    """The optimiser steps a training run still needs: none once its final checkpoint exists,
    else its steps less those its resume state holds."""
    if (Path(cfg.out) / "final.safetensors").is_file():
        return 0
    return max(0, cfg.steps - resumed_step(Path(cfg.out)))


def _to_train(cfg: TrainConfig, left: int) -> str:
    """A run's plan state: to train, with the steps a resume state already holds."""
    return "to train" + (f" ({cfg.steps - left}/{cfg.steps} steps done)" if left < cfg.steps
                         else "")


def _seeded_plan(exp: Experiment, r: dict[str, float], n_val: int, per_model: int,
                 journal: dict) -> list[PhaseCost]:
    """The stage1 / policies / select / test rows of a plan of several training seeds: each
    seed's missing runs, selections and test episodes (the expert's once)."""
    scale, par, seeds = exp.scale_config, max(1, min(exp.workers, 2)), exp.train_seeds
    n = len(seeds)
    plans = exp.seeded_trains()
    final = {name: (Path(c.out) / "final.safetensors").is_file() for name, c in plans.items()}
    left = {name: steps_left(c) for name, c in plans.items()}
    stage1_left = [left[name] for name, done in final.items()
                   if unseeded_name(name) == "stage1" and not done]
    stage1_todo = len(stage1_left)
    n_stage1 = sum(unseeded_name(name) == "stage1" for name in final)
    pairs = stage1_todo // 2 if par >= 2 else 0
    paired, lone = stage1_left[:2 * pairs], stage1_left[2 * pairs:]
    stage1_min = (r.get("stage1_pair_step_s", r["stage1_step_s"]) * sum(paired) / 2
                  + r["stage1_step_s"] * sum(lone)) / 60.0
    arms = len(exp.policies)
    runs_todo = sum(not final[seeded_name(run, t)] for t in seeds for run in exp.policies)
    policy_left = sum(left[seeded_name(run, t)] for t in seeds for run in exp.policies)
    unselected = {(t, run) for t in seeds for run in exp.policies
                  if not (Path(exp.trains(t)[run].out) / "selected.json").is_file()}
    selected = sorted(set(seeds) - {t for t, _ in unselected})
    entry = journal.get("test", {})
    tested = set(entry.get("train_seeds", []))
    # a journal from before "models": its seeds' base arms (an added arm is then priced)
    done = set(entry.get("models", {seeded_name(arm, t) for t in tested
                                    for arm in POLICY_MODELS.values()}))
    test_policies = sum(m not in done for m in exp.seeded_arms())
    test_expert = 0 if tested & set(seeds) else 1
    tested_seeds = [t for t in seeds if {seeded_name(arm, t) for arm in exp.policies.values()}
                    <= done]
    batch = exp.trains(seeds[0])["stage1"].batch_size
    return [
        PhaseCost("stage1", (f"one Stage 1 for all {n} seeds" if exp.shared_stage1 else
                             f"{n} seeds") + f" x {scale.stage1_budget}, batch {batch}"
                  + (", 2 side by side" if par >= 2 and n_stage1 > 1 else ""), stage1_min,
                  (_to_train(plans["stage1"], left["stage1"]) if stage1_todo else "done")
                  if exp.shared_stage1 else f"{n - stage1_todo}/{n} seeds done"),
        PhaseCost("policies", f"{n} seeds x {arms} policies, {scale.stage2_steps} steps each",
                  policy_left * r["train_step_s"] / par / 60.0,
                  f"{arms * n - runs_todo}/{arms * n} runs done"),
        PhaseCost("select", f"{n} seeds x {n_val} val episodes",
                  len(unselected) * n_val / arms * r["eval_episode_s"] / par / 60.0,
                  f"{len(selected)}/{n} seeds done"),
        PhaseCost("test", f"{per_model * (arms * n + 1)} test episodes ({arms * n + 1} models)",
                  (test_policies * r["eval_episode_s"] + test_expert * r["episode_s"])
                  * per_model / par / 60.0,
                  f"{len(tested_seeds)}/{n} seeds done"),
    ]


def episode_counts(exp: Experiment) -> tuple[int, int]:
    """The val episodes of one training seed's selection, and the test episodes per model."""
    scale = exp.scale_config
    n_val = len(exp.policies) * len(scale.select_at) * len(TARGET_TASKS) * scale.val_trials
    per_model = (len(REAL_WORLD_TASKS) * len(scale.scenarios) * scale.real_world_trials
                 + (len(SIMPLER_TASKS) + len(SHARED_SCENE) * exp.grounding)
                 * scale.simpler_trials)
    return n_val, per_model


def plan(exp: Experiment, rates: dict[str, float] | None = None) -> list[PhaseCost]:
    """Every phase's work, its estimated minutes on this machine (from `measure_rates`) for
    what is still missing, and what of it exists (so a resumed run shows what is left)."""
    r = rates or measure_rates(exp)
    scale, data, par = exp.scale_config, exp.root / "data", max(1, min(exp.workers, 2))
    play_eps = math.ceil(scale.play_hours * 3600 / 12.0)
    have = {k: len(list_episodes(data / k)) if (data / k).is_dir() else 0
            for k in ("play", "other_task", "expert")}
    other = scale.other_task_episodes * len(OTHER_TASKS)
    demos = sum(scale.real_world_demos if t in REAL_WORLD_TASKS else scale.simpler_demos
                for t in exp.demo_tasks)
    arms = len(exp.policies)
    n_val, per_model = episode_counts(exp)
    journal = read_journal(exp)

    missing_play = max(0, play_eps - have["play"])

    def cost(missing_units, per_unit_s, workers=par):
        return max(0, missing_units) * per_unit_s / workers / 60.0

    rows = [
        PhaseCost("play", f"{scale.play_hours:g} robot-h ({play_eps} episodes), p_object "
                  f"{scale.p_object:g}",
                  cost(missing_play * 12.0, 1 / r["play_robot_s_per_s"])
                  + cost(math.ceil(missing_play / PlayConfig().reset_every), r["play_session_s"]),
                  f"{have['play']}/{play_eps} episodes"),
        PhaseCost("other_tasks", f"{len(OTHER_TASKS)} tasks x {scale.other_task_episodes} "
                  "attempts", cost(other - have["other_task"], r["episode_s"]),
                  f"{have['other_task']}/{other} episodes"),
        PhaseCost("demos", f"{len(exp.demo_tasks)} tasks, {demos} demos",
                  cost(demos - have["expert"], r["episode_s"]),
                  f"{have['expert']}/{demos} episodes"),
    ]
    if exp.seeded:
        return rows + _seeded_plan(exp, r, n_val, per_model, journal)
    plans = exp.trains()
    left = {n: steps_left(c) for n, c in plans.items()}
    runs = {n: (Path(c.out) / "final.safetensors").is_file() for n, c in plans.items()}
    trained = all(runs[run] for run in exp.policies)
    selected = journal.get("select", {}).get("done")
    tested = journal.get("test", {}).get("done")
    rows += [
        PhaseCost("stage1", f"{scale.stage1_budget}, batch {plans['stage1'].batch_size}",
                  cost(left["stage1"], r["stage1_step_s"], 1),
                  "done" if runs["stage1"] else _to_train(plans["stage1"], left["stage1"])),
        PhaseCost("policies", f"{' + '.join(exp.policies.values())}, {scale.stage2_steps} "
                  "steps each, side by side", cost(sum(left[run] for run in exp.policies),
                                                   r["train_step_s"]),
                  "done" if trained else "to train"),
        PhaseCost("select", f"{n_val} val episodes ({len(scale.select_at)} checkpoints per "
                  "policy)", 0.0 if selected else cost(n_val, r["eval_episode_s"]),
                  "done" if selected else "to run"),
        PhaseCost("test", f"{(arms + 1) * per_model} test episodes ({arms + 1} models)",
                  0.0 if tested else cost(arms * per_model, r["eval_episode_s"])
                  + cost(per_model, r["episode_s"]),
                  "done" if tested else "to run"),
    ]
    return rows


def train_slots(exp: Experiment, res: dict[str, float]) -> int:
    """How many training runs a cluster of `res` (cluster.resources) runs at once: one per GPU
    when it has GPUs, else one per --train-cpus CPUs."""
    if res.get("GPU", 0) >= 1:
        return int(res["GPU"])
    return max(1, int(res.get("CPU", 0) // exp.train_cpus))


def on_cluster(exp: Experiment, rows: list[PhaseCost], res: dict[str, float]
               ) -> list[PhaseCost]:
    """The plan's rows with their minutes on a cluster of `res` too, from this machine's rates:
    each phase's minutes here times its parallelism here, over its parallelism there (one
    task per CPU for sessions, attempts and trials; `train_slots` training runs at once; a
    phase never spreads wider than its tasks). GPU training is priced at the CPU rate."""
    scale, par, cpus = exp.scale_config, max(1, min(exp.workers, 2)), max(1, int(res["CPU"]))
    n_seeds = len(exp.train_seeds) if exp.seeded else 1
    stage1_runs = 1 if (exp.shared_stage1 or not exp.seeded) else n_seeds
    sessions = math.ceil(scale.play_hours * 3600 / 12.0 / PlayConfig().reset_every)
    n_val, per_model = episode_counts(exp)
    n_test = per_model * (len(exp.policies) * n_seeds + 1)
    here_there = {
        "play": (par, min(cpus, sessions)),
        "other_tasks": (par, min(cpus, 2 * max(1, exp.workers))),
        "demos": (par, min(cpus, 2 * max(1, exp.workers))),
        "stage1": (2 if exp.seeded and stage1_runs > 1 and par >= 2 else 1,
                   min(stage1_runs, train_slots(exp, res))),
        "policies": (par, min(n_seeds * len(exp.policies), train_slots(exp, res))),
        "select": (par, min(cpus, n_val)),
        "test": (par, min(cpus, n_test)),
    }
    return [replace(r, cluster_minutes=r.minutes * here_there[r.phase][0]
                    / max(1, here_there[r.phase][1])) for r in rows]


def format_plan(rows: list[PhaseCost], rates: dict[str, float] | None = None,
                cluster: str | None = None) -> str:
    """The plan as a table, with the total (and a column for the cluster `cluster` names,
    where the rows price it)."""
    there = [r.cluster_minutes for r in rows]
    if None in there:
        lines = [f"{'phase':<12} {'work':<58} {'est. min':>8}  state"]
        lines += [f"{r.phase:<12} {r.work:<58} {r.minutes:>8.1f}  {r.state}" for r in rows]
        lines.append(f"{'total':<12} {'':<58} {sum(r.minutes for r in rows):>8.1f}")
    else:
        lines = [f"{'phase':<12} {'work':<58} {'min here':>8} {'cluster':>8}  state"]
        lines += [f"{r.phase:<12} {r.work:<58} {r.minutes:>8.1f} {r.cluster_minutes:>8.1f}  "
                  f"{r.state}" for r in rows]
        lines.append(f"{'total':<12} {'':<58} {sum(r.minutes for r in rows):>8.1f} "
                     f"{sum(there):>8.1f}")
        lines.append(f"cluster: {cluster or 'as Ray sees it'} (minutes from the rates "
                     "measured here)")
    if rates:
        lines.append("measured here: " + ", ".join(f"{k} {v:.3g}" for k, v in rates.items()))
    return "\n".join(lines)
