"""`tap experiment`: the TAP experiment end to end, from nothing.

Phases (PHASES), each skipping the work whose output exists, so an interrupted experiment
resumes where it stopped:

    play         random play (Algorithm 1) across every scene, resets, train visual pool
    other_tasks  task-irrelevant demos of OTHER_TASKS, failures kept, no instruction
    demos        expert demos of the target tasks, standard scene
    stage1       Stage 1 (inverse dynamics) on play + other-task demos
    policies     Stage 2 from Stage 1, and Standard BC from scratch, identical data and steps
    select       each policy's checkpoint chosen on `val` seeds (the same rule for both)
    test         the real-world protocol and the SIMPLER four on `test` seeds, selected
                 checkpoints only

`tap experiment --plan` measures this machine's rates on a few steps of each kind of work
and prints what every phase will cost (and what of it already exists) before anything runs.
`phases.json` in the output folder keeps each phase's state and seconds across runs.
`--train-seeds 0 1 2` trains every arm (Stage 1, Stage 2 from that seed's Stage 1, Standard BC)
once per training seed into runs/seed<N>/, selects each seed's checkpoints on val by the same
rule and evaluates every seed's policies on the same test seeds, stored as <model>@seed<N>;
the data phases are shared (their seed stays `--seed`). Without it, one training run with
`--seed`, in runs/<name>/ (the layout of the fixtures).
Comparisons after the phases (`--compare`): data_efficiency (TAP and BC with fewer demos per
task, each selected on val, tested on test) and azimuth (the selected policies over a
camera-azimuth grid on test seeds). `--export-fixtures` copies what the workbench pages need
into fixtures/, the comparisons' tables included.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import tyro

from tap_core.errors import AnalysisError, ConfigError
from tap_core.evaluation.grids import parse_sweep
from tap_core.evaluation.grounding import TABLE_FILE as GROUNDING_FILE
from tap_core.evaluation.grounding import (
    grounding_markdown,
    grounding_paired,
    grounding_table,
    store_rows,
)
from tap_core.evaluation.protocol import (
    EXPERT,
    PAPER_SCENARIOS,
    REAL_WORLD_TASKS,
    SIMPLER_TASKS,
    EvalConfig,
)
from tap_core.evaluation.runner import evaluate
from tap_core.evaluation.tables import (
    BC,
    EPISODE_COLUMNS,
    PHI_ONLY,
    SEED_EPISODES,
    SEED_RUN,
    SEED_RUNS_DIR,
    SEED_TABLES,
    TAP,
    format_tables,
    paired_tables,
    real_world_table,
    robustness_curve,
    seed_summary,
    seeded_name,
    simpler_table,
)
from tap_core.model import Stage
from tap_core.parallel import process_pool
from tap_core.sim import OTHER_TASKS, SHARED_SCENE
from tap_core.train import TrainConfig, resumed_step, train

TARGET_TASKS = tuple(dict.fromkeys(REAL_WORLD_TASKS + SIMPLER_TASKS))


PHASES = ("play", "other_tasks", "demos", "stage1", "policies", "select", "test")


@dataclass
class Scale:
    """How much of everything one experiment uses."""

    play_hours: float  # robot-hours of random play (the paper: 30)
    other_task_episodes: int  # attempts per task-irrelevant task, failures kept, no instruction
    real_world_demos: int  # expert demos per real-world task (the paper: 200)
    simpler_demos: int  # expert demos per other SIMPLER task
    stage1_steps: int  # Stage 1 optimiser steps
    stage2_steps: int  # Stage 2 and Standard BC optimiser steps (identical)
    real_world_trials: int  # test trials per scenario per real-world task (the paper: 20)
    simpler_trials: int  # test trials per SIMPLER task (SIMPLER: 24 layouts)
    val_trials: int  # val trials per target task and candidate checkpoint (standard scene)
    scenarios: tuple[str, ...] = PAPER_SCENARIOS  # the real-world protocol's scenarios
    select_at: tuple[float, ...] = (0.25, 0.5, 1.0)  # candidate checkpoints, share of the steps
    p_object: float = 0.8  # play's share of low waypoints aimed at objects (0: Algorithm 1)
    expert_noise: float = 0.3  # teleoperator-like jitter of the expert demos
    eval_every: int = 1000  # checkpoint / validation interval
    train: dict = field(default_factory=dict)
    """TrainConfig fields every run of the scale sets (the rest are TrainConfig's defaults)"""
    stage1: dict = field(default_factory=dict)
    """TrainConfig fields of Stage 1 alone, over `train` (until_r2: stage1_steps is then the
    bound)"""

    def recipe(self, **fields) -> TrainConfig:
        """A TrainConfig of this scale's recipe, with `fields` (stage, data, out, steps...)."""
        return TrainConfig(**{"eval_every": self.eval_every, **self.train, **fields})

    @property
    def stage1_budget(self) -> str:
        """Stage 1's steps as a plan states them: the count, or with until_r2 the bound."""
        r2 = self.stage1.get("until_r2")
        return (f"{self.stage1_steps} steps" if r2 is None else
                f"until dx, dy, dz R² >= {r2:g}, at most {self.stage1_steps} steps")


SCALES = {
    "smoke": Scale(play_hours=0.01, other_task_episodes=1, real_world_demos=3, simpler_demos=1,
                   stage1_steps=20, stage2_steps=20, real_world_trials=1, simpler_trials=1,
                   val_trials=1, scenarios=("standard", "viewpoint"), select_at=(0.5, 1.0),
                   eval_every=10, train={"batch_size": 8}),
    "default": Scale(play_hours=5.0, other_task_episodes=20, real_world_demos=200,
                     simpler_demos=60, stage1_steps=5000, stage2_steps=12000,
                     real_world_trials=20, simpler_trials=24, val_trials=12),
    # the scarce-demo regime the paper's claim is about: 25 demos per real-world task and the
    # data-efficiency comparison's step rule (the default's steps x 25 / 200) and, as there,
    # the final checkpoint (at 1,500 steps the comparison's candidates all fall on it), and 12
    # test trials per cell and training seed (36 per arm over 3 seeds); the rest is the
    # default's, so its play and other-task data are the default's (same seed)
    "scarce": Scale(play_hours=5.0, other_task_episodes=20, real_world_demos=25,
                    simpler_demos=60, stage1_steps=5000, stage2_steps=1500,
                    real_world_trials=12, simpler_trials=12, val_trials=12, eval_every=250,
                    select_at=(1.0,)),
    # the same regime at 50 demos per real-world task: the data-efficiency comparison's steps
    # (12,000 x 50 / 200) and its candidates (the default's select_at and eval_every: steps
    # 1,000 and 3,000)
    "scarce50": Scale(play_hours=5.0, other_task_episodes=20, real_world_demos=50,
                      simpler_demos=60, stage1_steps=5000, stage2_steps=3000,
                      real_world_trials=12, simpler_trials=12, val_trials=12),
}
# the scarce regime with a Stage 1 that solves its objective first: trained until its
# validation R² (held-out play episodes) of dx, dy and dz each reaches 0.8, checked every 1,000
# steps, at most 40,000 steps; the rest (data, Stage 2 / BC recipe, trials) is the scarce scale's
SCALES["scarce_r2"] = replace(SCALES["scarce"], stage1_steps=40000,
                              stage1={"until_r2": 0.8, "eval_every": 1000})


@dataclass
class Experiment:
    """One experiment run into `out`."""

    scale: Literal[tuple(SCALES)] = "smoke"  # a SCALES name
    out: str = "runs/experiment"  # output folder
    workers: int = 2  # processes for collection and evaluation
    seed: int = 0  # seeds data and training (evaluation seeds come from the val / test splits)
    p_object: float | None = None
    """play's share of object-aimed low waypoints, in place of the scale's (0: Algorithm 1)"""
    train_seeds: tuple[int, ...] | None = None
    """train every arm once per training seed (runs/seed<N>/, test rows as <model>@seed<N>),
    each selected on val, all on the same test seeds; the data stays --seed's. Unset: one
    training run with --seed (runs/<name>/)"""
    phi_only: bool = False
    """also train TAP from Stage 1's phi only (f_theta and head re-initialised), tested as
    tap_phi_only: the ablation of what of Stage 1 carries over"""
    shared_stage1: bool = False
    """with --train-seeds: one Stage 1 (of --seed, in runs/stage1) that every seed's Stage 2
    starts from, so the seeds vary Stage 2 and BC only (the seed spread then leaves out Stage
    1's)"""
    grounding: bool = False
    """also collect demos on the shared table (every object of SHARED_SCENE_TASKS on one
    table, so only the instruction tells the task; the SIMPLER demo count each) and test every
    policy there too: the report's grounding table"""
    timings: tyro.conf.Suppress[dict[str, float]] = field(default_factory=dict)
    """seconds per phase, filled in by run()"""

    def __post_init__(self) -> None:
        if self.scale not in SCALES:
            raise ConfigError(f"scale must be one of {sorted(SCALES)}, got {self.scale!r}")
        if self.p_object is not None and not 0.0 <= self.p_object <= 1.0:
            raise ConfigError(f"p_object must be in [0, 1], got {self.p_object}")
        if self.shared_stage1 and self.train_seeds is None:
            raise ConfigError("shared_stage1 shares one Stage 1 among --train-seeds: give "
                              "--train-seeds")
        if self.train_seeds is not None:
            self.train_seeds = tuple(int(s) for s in self.train_seeds)
            if not self.train_seeds or len(set(self.train_seeds)) < len(self.train_seeds):
                raise ConfigError(f"train_seeds must name distinct seeds, got "
                                  f"{list(self.train_seeds)}")
            if min(self.train_seeds) < 0:
                raise ConfigError(f"train_seeds must be >= 0, got {list(self.train_seeds)}")

    @property
    def s(self) -> Scale:
        scale = SCALES[self.scale]
        return scale if self.p_object is None else replace(scale, p_object=self.p_object)

    @property
    def root(self) -> Path:
        return Path(self.out)

    @property
    def seeded(self) -> bool:
        """Whether the arms are trained once per training seed (--train-seeds)."""
        return self.train_seeds is not None

    @property
    def demo_tasks(self) -> tuple[str, ...]:
        """The tasks of the expert demos: TARGET_TASKS, and with --grounding SHARED_SCENE's."""
        return TARGET_TASKS + (tuple(SHARED_SCENE) if self.grounding else ())

    @property
    def policies(self) -> dict[str, str]:
        """The trained policies' runs -> results-store names: POLICY_MODELS, and with
        --phi-only the Stage-1-phi-only arm."""
        return POLICY_MODELS | (PHI_ONLY_RUN if self.phi_only else {})

    def trains(self, train_seed: int | None = None) -> dict[str, TrainConfig]:
        """The training runs: Stage 1, Stage 2 from it, Standard BC from scratch (with
        --phi-only also Stage 2 from Stage 1's phi alone); of
        `train_seed` (in runs/seed<N>/, trained with that seed), or without one the single
        run (in runs/, trained with `seed`)."""
        data, runs = self.root / "data", self.root / "runs"
        seed = self.seed if train_seed is None else int(train_seed)
        shared = runs  # where --shared-stage1's one Stage 1 lives
        if train_seed is not None:
            runs = runs / f"seed{seed}"
        stage1_runs, stage1_seed = (shared, self.seed) if self.shared_stage1 else (runs, seed)
        policy = dict(data=[str(data / "expert")], steps=self.s.stage2_steps, seed=seed)
        stage1 = str(stage1_runs / "stage1" / "final.safetensors")
        plans = {
            "stage1": self.s.recipe(stage=Stage.INVERSE_DYNAMICS, out=str(stage1_runs / "stage1"),
                                    data=[str(data / "play"), str(data / "other_task")],
                                    steps=self.s.stage1_steps, seed=stage1_seed,
                                    **self.s.stage1),
            "stage2": self.s.recipe(stage=Stage.BEHAVIOR_CLONING, out=str(runs / "stage2"),
                                    init_from=stage1, **policy),
            "bc": self.s.recipe(stage=Stage.BEHAVIOR_CLONING, out=str(runs / "bc"), **policy),
        }
        if self.phi_only:
            plans["stage2_phi"] = self.s.recipe(
                stage=Stage.BEHAVIOR_CLONING, out=str(runs / "stage2_phi"), init_from=stage1,
                reinit=("f_theta", "head"), **policy)
        return plans

    def seeded_trains(self) -> dict[str, TrainConfig]:
        """Every training run of --train-seeds, named <run>@seed<N> (stage1@seed0, ...); with
        --shared-stage1 the one Stage 1 as stage1."""
        plans = {seeded_name(run, s): cfg for s in self.train_seeds or ()
                 for run, cfg in self.trains(s).items()
                 if not (self.shared_stage1 and run == "stage1")}
        return ({"stage1": self.trains()["stage1"]} if self.shared_stage1 else {}) | plans

    def single_seed(self, what: str) -> None:
        """Refuse `what` for an experiment of several training seeds (it reads one run)."""
        if self.seeded:
            raise ConfigError(f"{what} reads the single training run; this experiment has "
                              f"--train-seeds {' '.join(map(str, self.train_seeds))}: run it "
                              "on an experiment without --train-seeds")


# ----------------------------------------------------------------------------- data phases
def collect_play_phase(exp: Experiment) -> dict:
    """Random play across every scene, sessions spread over the workers."""
    from tap_core.data.collect import collect_play
    from tap_core.data.play import PlayConfig

    return collect_play(exp.s.play_hours, exp.root / "data" / "play", exp.workers,
                        seed=exp.seed, cfg=PlayConfig(p_object=exp.s.p_object))


def collect_other_tasks(exp: Experiment) -> dict:
    """Task-irrelevant demos: every attempt kept (failed ones too), no instruction, each
    attempt's scene drawn from the train visual pool."""
    from tap_core.data.collect import collect_expert

    return {task: collect_expert(task, exp.s.other_task_episodes, exp.root / "data" /
                                 "other_task", exp.workers, seed=exp.seed,
                                 noise=exp.s.expert_noise, source="other_task", visuals="train")
            for task in OTHER_TASKS}


def collect_demos(exp: Experiment) -> dict:
    """Expert demos of the target tasks in the standard scene (Stage 2 / BC data), and with
    --grounding of the shared table's tasks."""
    from tap_core.data.collect import collect_expert

    return {task: collect_expert(
        task, exp.s.real_world_demos if task in REAL_WORLD_TASKS else exp.s.simpler_demos,
        exp.root / "data" / "expert", exp.workers, seed=exp.seed + 1, noise=exp.s.expert_noise)
        for task in exp.demo_tasks}


# ----------------------------------------------------------------------------- training
def train_stage1(exp: Experiment) -> dict[str, str]:
    """Stage 1 in one process; with several training seeds, two seeds' side by side (as the
    policies phase trains), a lone one in one process."""
    if exp.seeded:
        plans = exp.seeded_trains()
        return _train_in_pairs(exp, {n: c for n, c in plans.items() if _run(n) == "stage1"})
    return _train_all(exp, {"stage1": exp.trains()["stage1"]}, workers=1)


def train_policies(exp: Experiment) -> dict[str, str]:
    """Stage 2 and Standard BC side by side: two single-threaded processes (on 2 cores about
    twice the throughput of one after the other with 2 threads each). With several training
    seeds each seed's pair in turn, each Stage 2 from its own seed's Stage 1."""
    if exp.seeded:
        plans = exp.seeded_trains()
        return _train_in_pairs(exp, {n: c for n, c in plans.items()
                                     if _run(n) != "stage1"})
    plans = exp.trains()
    return _train_in_pairs(exp, {n: plans[n] for n in exp.policies})


def _run(name: str) -> str:
    """The run of a seeded plan's name: stage2@seed1 -> stage2."""
    return name.split("@")[0]


def _train_in_pairs(exp: Experiment, plans: dict[str, TrainConfig]) -> dict[str, str]:
    """The missing plans two at a time side by side (with 2+ workers), in order; a last lone
    one in this process. Finished plans are skipped, interrupted ones resumed (_train_all)."""
    todo = [n for n, c in plans.items() if not (Path(c.out) / "final.safetensors").is_file()]
    step = 2 if exp.workers >= 2 else 1
    for i in range(0, len(todo), step):
        _train_all(exp, {n: plans[n] for n in todo[i:i + step]}, workers=exp.workers)
    return {name: str(Path(cfg.out) / "final.safetensors") for name, cfg in plans.items()}


def _train_all(exp: Experiment, plans: dict[str, TrainConfig], workers: int) -> dict[str, str]:
    """Train the plans whose final checkpoint is missing (resuming any interrupted one)."""
    todo = {n: c for n, c in plans.items() if not (Path(c.out) / "final.safetensors").is_file()}
    for cfg in todo.values():
        cfg.resume = (Path(cfg.out) / "resume.json").is_file()
    if workers < 2 or len(todo) < 2:
        for name, cfg in todo.items():
            exp.timings[f"train.{name}"] = _timed_train(cfg)
    else:
        with process_pool(min(workers, len(todo))) as pool:
            futures = {name: pool.submit(_timed_train, cfg) for name, cfg in todo.items()}
            for name, future in futures.items():
                exp.timings[f"train.{name}"] = future.result()
    return {name: str(Path(cfg.out) / "final.safetensors") for name, cfg in plans.items()}


def _timed_train(cfg: TrainConfig) -> float:
    t0 = time.time()
    train(cfg)
    return round(time.time() - t0, 1)


# ----------------------------------------------------------------------------- selection
POLICY_MODELS = {"stage2": TAP, "bc": BC}  # run -> results-store name
PHI_ONLY_RUN = {"stage2_phi": PHI_ONLY}  # --phi-only's arm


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


def select_checkpoints(exp: Experiment) -> dict[str, str]:
    """Stage 2's and Standard BC's checkpoints, chosen on val by `select`; with several
    training seeds each seed's by the same rule on the same val seeds (val rows in
    results-val-seed<N>.db, selection-seed<N>.csv), keyed <run>@seed<N>."""
    if not exp.seeded:
        return select(exp, {run: Path(exp.trains()[run].out) for run in exp.policies},
                      exp.s.stage2_steps)
    chosen = {}
    for seed in exp.train_seeds:
        outs = {run: Path(exp.trains(seed)[run].out) for run in exp.policies}
        picked = select(exp, outs, exp.s.stage2_steps, f"seed{seed}")
        chosen |= {seeded_name(run, seed): path for run, path in picked.items()}
    return chosen


def select(exp: Experiment, outs: dict[str, Path], steps: int, tag: str = "") -> dict[str, str]:
    """Each run's checkpoint chosen on `val` (mean success over the target tasks, standard
    scene; ties go to the later step), the same rule for every run. The chosen one is copied to
    <out>/selected.safetensors with `selected_on: val` and the evidence in its sidecar."""
    import pandas as pd

    from tap_core import checkpoint

    models = {f"{run}@{step}": str(path) for run, out in outs.items()
              for step, path in candidates(out, steps, exp.s.select_at).items()}
    cfg = EvalConfig(models=models, tasks=list(TARGET_TASKS), scenarios=["standard"],
                     trials=exp.s.val_trials, workers=exp.workers, split="val",
                     store_url=_store(exp, "-".join(filter(None, ("val", tag)))))
    rates = evaluate(cfg).groupby("model")["success"].mean()
    chosen = {}
    for run, out in outs.items():
        scores = {int(m.split("@")[1]): float(rates.get(m, float("nan"))) for m in models
                  if m.split("@")[0] == run}
        step = max(scores, key=lambda k: (scores[k], k))
        meta = checkpoint.read_sidecar(models[f"{run}@{step}"])
        shutil.copy2(models[f"{run}@{step}"], out / "selected.safetensors")
        meta.update(selected_on="val", selection={
            "split": "val", "step": step, "val_success_by_step": scores,
            "trials_per_task": exp.s.val_trials, "tasks": list(TARGET_TASKS)})
        (out / "selected.json").write_text(json.dumps(meta, indent=1))
        chosen[run] = str(out / "selected.safetensors")
    pd.DataFrame(rates).to_csv(exp.root / f"selection{'-' + tag if tag else ''}.csv")
    return chosen


def _store(exp: Experiment, name: str) -> str:
    """results.db holds the default's test rows (what the pages show); val rows and the
    comparisons' rows go to results-<name>.db beside it."""
    file = "results.db" if name == "test" else f"results-{name}.db"
    return f"sqlite:///{(exp.root / file).resolve()}"


# ----------------------------------------------------------------------------- test
def tested_models(exp: Experiment, paths: dict[str, str]) -> dict[str, str]:
    """Results-store name -> checkpoint of what the test phase evaluates: tap_stage2 and
    standard_bc (with several training seeds tap_stage2@seed<N>, ... for each seed), and the
    expert once."""
    if not exp.seeded:
        return {name: paths[run] for run, name in exp.policies.items()} | {EXPERT: EXPERT}
    return {seeded_name(name, seed): paths[seeded_name(run, seed)]
            for seed in exp.train_seeds for run, name in exp.policies.items()} | {EXPERT: EXPERT}


def evaluate_models(exp: Experiment, paths: dict[str, str]):
    """The real-world protocol (2 tasks x scenarios x trials) and the SIMPLER four, on `test`
    seeds, with the checkpoints `select` chose on `val` (every training seed's on the same
    seeds)."""
    import pandas as pd

    models = tested_models(exp, paths)
    simpler = EvalConfig(models=models, tasks=list(SIMPLER_TASKS), scenarios=["standard"],
                         trials=exp.s.simpler_trials, workers=exp.workers, split="test",
                         store_url=_store(exp, "test"))
    parts = [_evaluate_real_world(exp, models, "test"), evaluate(simpler)]
    if exp.grounding:
        parts.append(evaluate(replace(simpler, tasks=list(SHARED_SCENE))))
    df = pd.concat(parts)
    return df.drop_duplicates(["uid", "model"]).reset_index(drop=True)


def _evaluate_real_world(exp: Experiment, models: dict[str, str], store: str,
                         overrides: dict[str, dict] | None = None, trials: int | None = None):
    """The real-world tasks on test seeds into results-<store>.db (results.db for test): the
    protocol's scenarios, or the grid points of `overrides`."""
    return evaluate(EvalConfig(models=models, tasks=list(REAL_WORLD_TASKS),
                               scenarios=list(overrides or exp.s.scenarios),
                               overrides=overrides or {},
                               trials=trials or exp.s.real_world_trials, workers=exp.workers,
                               split="test", store_url=_store(exp, store)))


# ----------------------------------------------------------------------------- comparisons
def demo_subset(exp: Experiment, k: int) -> Path:
    """A dataset root of the first `k` demos (by name) of each real-world task and every demo
    of the other target tasks, as symlinks to the experiment's expert episodes."""
    from tap_core.data.episode import list_episodes, read_meta

    root = exp.root / "data" / f"expert_{k}" / "episodes"
    root.mkdir(parents=True, exist_ok=True)
    kept: dict[str, int] = {}
    for ep in list_episodes(exp.root / "data" / "expert"):
        task = read_meta(ep)["task"]
        if task in REAL_WORLD_TASKS and kept.get(task, 0) >= k:
            continue
        kept[task] = kept.get(task, 0) + 1
        if not (root / ep.name).exists():
            (root / ep.name).symlink_to(ep.resolve(), target_is_directory=True)
    return root.parent


def data_efficiency(exp: Experiment, demos: tuple[int, ...] = (25, 50, 100)):
    """TAP and Standard BC with `demos` per real-world task (the same step rule for both: steps
    in proportion to the demos, the default's steps at its demo count), each selected on val as
    the default is, then the real-world protocol on test. The default run is the last row (its
    demo count). Results in results-demos.db and data_efficiency.csv."""
    import pandas as pd

    from tap_core.store import read_results

    exp.single_seed("--compare data_efficiency")
    plans = exp.trains()
    rows = []
    for k in demos:
        steps = max(exp.s.eval_every, round(exp.s.stage2_steps * k / exp.s.real_world_demos))
        runs = {}
        for run in POLICY_MODELS:
            cfg = replace(plans[run], data=[str(demo_subset(exp, k))], steps=steps,
                          out=str(exp.root / "runs" / f"{run}_demos{k}"))
            runs[f"{run}_demos{k}"] = cfg
        _train_all(exp, runs, workers=exp.workers)
        chosen = select(exp, {run: Path(cfg.out) for run, cfg in runs.items()}, steps,
                        f"demos{k}")
        df = _evaluate_real_world(exp, {f"{POLICY_MODELS[r]}_demos{k}": chosen[f"{r}_demos{k}"]
                                        for r in POLICY_MODELS}, "demos")
        rows.append(df.assign(demos=k, model=df["model"].str.removesuffix(f"_demos{k}")))
    default = read_results(_store(exp, "test"))
    default = default[default["task"].isin(REAL_WORLD_TASKS)
                      & default["model"].isin(POLICY_MODELS.values())]
    rows.append(default.assign(demos=exp.s.real_world_demos))
    table = pd.concat(rows).groupby(["demos", "model", "task", "scenario"], as_index=False)[
        "success"].agg(["mean", "count"])
    table.to_csv(exp.root / "data_efficiency.csv", index=False)
    return table


STAGE1_SHARES = (0.4, 0.7)  # the paper's 8k and 14k of its 20k episodes; 1.0 is the default


def stage1_subset(exp: Experiment, share: float) -> Path:
    """A dataset root of `share` of the play and of the task-irrelevant episodes, as symlinks:
    each kind in one seeded order, its first round(share * n) kept, so a smaller share's
    episodes are all in every larger one."""
    import numpy as np

    from tap_core.data.episode import list_episodes

    if not 0.0 < share <= 1.0:
        raise ConfigError(f"a Stage 1 share must be in (0, 1], got {share}")
    root = exp.root / "data" / f"stage1_{round(100 * share)}" / "episodes"
    root.mkdir(parents=True, exist_ok=True)
    for kind in ("play", "other_task"):
        episodes = list_episodes(exp.root / "data" / kind)
        order = np.random.default_rng(exp.seed).permutation(len(episodes))
        for i in order[: round(share * len(episodes))]:
            if not (root / episodes[i].name).exists():
                (root / episodes[i].name).symlink_to(episodes[i].resolve(),
                                                     target_is_directory=True)
    return root.parent


def stage1_scale(exp: Experiment, shares: tuple[float, ...] = STAGE1_SHARES):
    """TAP with Stage 1 on `shares` of the task-agnostic episodes (the paper's 8k / 14k / 20k
    analogue): for each, Stage 1 with the default's steps, Stage 2 from it with the default's
    steps, the checkpoint chosen on val, then the SIMPLER four on test. The default run is the
    share-1.0 row, and Standard BC's row shows where no Stage 1 lands. Rows in
    results-stage1.db, the table (the paper's layout, a row per share) in stage1_scale.csv."""
    import pandas as pd

    from tap_core.data.episode import list_episodes
    from tap_core.store import read_results

    exp.single_seed("--compare stage1_scale")
    plans, runs = exp.trains(), exp.root / "runs"
    tags = {share: f"s{round(100 * share)}" for share in shares}
    stage1 = {f"stage1_{tag}": replace(plans["stage1"], data=[str(stage1_subset(exp, share))],
                                       out=str(runs / f"stage1_{tag}"))
              for share, tag in tags.items()}
    _train_all(exp, stage1, workers=exp.workers)
    stage2 = {f"stage2_{tag}": replace(plans["stage2"], out=str(runs / f"stage2_{tag}"),
                                       init_from=str(runs / f"stage1_{tag}" / "final.safetensors"))
              for tag in tags.values()}
    _train_all(exp, stage2, workers=exp.workers)
    chosen = select(exp, {run: Path(cfg.out) for run, cfg in stage2.items()},
                    exp.s.stage2_steps, "stage1")
    models = {f"tap_stage2_{tag}": chosen[f"stage2_{tag}"] for tag in tags.values()}
    df = evaluate(EvalConfig(models=models, tasks=list(SIMPLER_TASKS), scenarios=["standard"],
                             trials=exp.s.simpler_trials, workers=exp.workers, split="test",
                             store_url=_store(exp, "stage1")))
    counts = [len(list_episodes(exp.root / "data" / k)) for k in ("play", "other_task")]
    default = read_results(_store(exp, "test"))
    default = default[default["task"].isin(SIMPLER_TASKS)
                      & default["model"].isin(POLICY_MODELS.values())]
    table = simpler_table(pd.concat([df, default]))
    share_of = {f"tap_stage2_{tag}": share for share, tag in tags.items()} | {
        POLICY_MODELS["stage2"]: 1.0, POLICY_MODELS["bc"]: 0.0}
    table.insert(1, "stage1_share", table["model"].map(share_of))
    table.insert(2, "stage1_episodes", [sum(round(v * n) for n in counts)
                                        for v in table["stage1_share"]])
    table = table.sort_values("stage1_share").reset_index(drop=True)
    table.to_csv(exp.root / "stage1_scale.csv", index=False)
    return table


AZIMUTH_SWEEP = "camera.azimuth=-30:30:5"  # held-out poses beyond the train pool's +-2.5 deg


def azimuth_curve(exp: Experiment, sweep: str = AZIMUTH_SWEEP, trials: int = 4):
    """The selected policies over a camera-azimuth grid on the real-world tasks, test seeds.
    Rows in results-azimuth.db, the curve (success % with Wilson bounds per point) in
    azimuth_curve.csv."""
    exp.single_seed("--compare azimuth")
    models = {name: str(Path(exp.trains()[run].out) / "selected.safetensors")
              for run, name in POLICY_MODELS.items()}
    df = _evaluate_real_world(exp, models, "azimuth", overrides=parse_sweep(sweep), trials=trials)
    curve = robustness_curve(df)
    curve.to_csv(exp.root / "azimuth_curve.csv", index=False)
    return curve


# ----------------------------------------------------------------------------- run
RECIPE_FILE = "recipe.json"  # in the run folder: what its data and checkpoints were made with


def recipe(exp: Experiment) -> dict:
    """What a run folder's data and checkpoints depend on: the scale's name and settings
    (with --p-object's), the data seed and whether one Stage 1 is shared. The options that
    only add work (more training seeds, --phi-only, --grounding) are not part of it."""
    return json.loads(json.dumps({"scale": exp.scale, "scale_config": asdict(exp.s),
                                  "seed": exp.seed, "shared_stage1": exp.shared_stage1}))


def _recorded_recipe(root: Path) -> dict | None:
    """The recipe `root` was made with: recipe.json, or for a run made before it existed the
    same fields of its experiment.json (None: a new folder). Both are read as untrusted."""
    for name in (RECIPE_FILE, "experiment.json"):
        path = root / name
        if not path.is_file():
            continue
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ConfigError(f"{path} is not readable JSON ({err}): is {root} an experiment's "
                              "folder?") from err
        if not isinstance(data, dict) or not isinstance(data.get("scale_config"), dict):
            raise ConfigError(f"{path} records no experiment recipe: is {root} an "
                              "experiment's folder?")
        return {"scale": data.get("scale"), "scale_config": data["scale_config"],
                "seed": data.get("seed"), "shared_stage1": data.get("shared_stage1", False)}
    return None


def check_recipe(exp: Experiment, record: bool = False) -> None:
    """Refuse to resume, price or export the run folder with another recipe than it was made
    with (its data and checkpoints would be described as what they are not); with `record`,
    write the recipe of a folder that has none yet. Settings a newer Scale added are not
    compared."""
    recorded, mine = _recorded_recipe(exp.root), recipe(exp)
    if recorded is not None:
        theirs = recorded["scale_config"]
        diff = [f"{k} {recorded[k]!r} (asked: {mine[k]!r})" for k in ("scale", "seed",
                "shared_stage1") if recorded[k] != mine[k]]
        diff += [f"{k} {theirs[k]!r} (asked: {v!r})" for k, v in mine["scale_config"].items()
                 if k in theirs and theirs[k] != v]
        if diff:
            raise ConfigError(f"{exp.root} was made with another recipe: "
                              f"{'; '.join(diff[:6])}. Give the options it was made with, "
                              "or a new --out")
    if record and not (exp.root / RECIPE_FILE).is_file():
        exp.root.mkdir(parents=True, exist_ok=True)
        (exp.root / RECIPE_FILE).write_text(json.dumps(mine, indent=1))


def _journal(exp: Experiment) -> dict:
    path = exp.root / "phases.json"
    return json.loads(path.read_text()) if path.is_file() else {}


SEEDED_PHASES = ("stage1", "policies", "select", "test")  # the phases of each training seed


def _phase(exp: Experiment, name: str, fn, *args):
    """Run one phase, adding its seconds to phases.json, also when it is interrupted (so the
    seconds of every run add up; `done` only once it finished). With several training seeds
    a finished seeded phase also records the seeds it has finished (`train_seeds`), so a run
    with more seeds is priced and resumed for the new ones."""
    journal = _journal(exp)
    entry = journal.setdefault(name, {"seconds": 0.0, "done": False})
    t = time.time()
    try:
        result = fn(exp, *args)
        entry["done"] = True
        if exp.seeded and name in SEEDED_PHASES:
            entry["train_seeds"] = sorted(set(entry.get("train_seeds", []))
                                          | set(exp.train_seeds))
        if exp.seeded and name == "test":  # what was tested, so an arm added later is priced
            entry["models"] = sorted(set(entry.get("models", [])) | set(_seeded_arms(exp)))
        return result
    finally:
        entry["seconds"] = round(entry["seconds"] + time.time() - t, 1)
        exp.timings[name] = entry["seconds"]
        (exp.root / "phases.json").write_text(json.dumps(journal, indent=1))


@dataclass
class PhaseCost:
    """What one phase does and what it will cost on this machine."""

    phase: str
    work: str
    minutes: float  # estimate for the work still missing
    state: str  # what of it exists already


def measure_rates(exp: Experiment) -> dict[str, float]:
    """This machine's rates, measured on a few steps of each kind of work in a scratch folder:
    robot-seconds of play per wall-second, wall seconds per expert / evaluation episode, per
    Stage 1 step (one process, as its phase trains) and per Stage 2 / BC step as the policies
    phase trains them: with 2 workers, two single-threaded processes side by side (a step of
    one of them); with 1, one process after the other. With several training seeds and 2
    workers also a Stage 1 step of two side by side (`stage1_pair_step_s`), as the stage1
    phase then trains them."""
    import tempfile

    from tap_core.data.collect import collect_expert, collect_play
    from tap_core.data.play import PlayConfig

    with tempfile.TemporaryDirectory(prefix="tap-plan-") as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        play = collect_play(0.004, tmp / "play", 1, seed=exp.seed, cfg=PlayConfig(reset_every=1))
        play_rate = play["robot_seconds_simulated"] / max(time.perf_counter() - t, 1e-9)
        t = time.perf_counter()
        collect_expert("put_carrot_on_plate", 1, tmp / "expert", 1, seed=exp.seed)
        episode_s = time.perf_counter() - t
        stage1_s = _step_seconds(exp, Stage.INVERSE_DYNAMICS, tmp / "play", tmp / "stage1")
        if min(exp.workers, 2) < 2:
            train_s = _step_seconds(exp, Stage.BEHAVIOR_CLONING, tmp / "expert", tmp / "bc")
        else:  # what the policies phase runs: two single-threaded trainings at once
            with process_pool(2) as pool:
                futures = [pool.submit(_step_seconds, exp, Stage.BEHAVIOR_CLONING,
                                       tmp / "expert", tmp / f"bc{i}") for i in range(2)]
                train_s = sum(f.result() for f in futures) / 2
        rates = {"play_robot_s_per_s": play_rate, "episode_s": episode_s,
                 "stage1_step_s": stage1_s, "train_step_s": train_s}
        if exp.seeded and len(exp.train_seeds) > 1 and exp.workers >= 2:
            with process_pool(2) as pool:
                futures = [pool.submit(_step_seconds, exp, Stage.INVERSE_DYNAMICS, tmp / "play",
                                       tmp / f"stage1_{i}") for i in range(2)]
                rates["stage1_pair_step_s"] = sum(f.result() for f in futures) / 2
    return rates


def _step_seconds(exp: Experiment, stage: Stage, data: Path, out: Path) -> float:
    """Seconds per training step in steady state (the second of two 6-step windows: without
    setup and the first step's warm-up). Stage 1 runs phi on two frames per sample."""
    cfg = exp.s.recipe(stage=stage, out=str(out), data=[str(data)], steps=12, eval_every=6,
                       seed=exp.seed, val_fraction=0.0)
    train(cfg, progress=False)
    last = (out / "metrics.jsonl").read_text().splitlines()[-1]
    return cfg.batch_size / json.loads(last)["samples_per_s"]


def steps_left(cfg: TrainConfig) -> int:
    """The optimiser steps a training run still needs: none once its final checkpoint exists,
    else its steps less those its resume state holds."""
    if (Path(cfg.out) / "final.safetensors").is_file():
        return 0
    return max(0, cfg.steps - resumed_step(Path(cfg.out)))


def plan(exp: Experiment, rates: dict[str, float] | None = None) -> list[PhaseCost]:
    """Every phase's work, its estimated minutes on this machine (from `measure_rates`) for
    what is still missing, and what of it exists (so a resumed run shows what is left)."""
    from tap_core.data.episode import list_episodes

    r = rates or measure_rates(exp)
    s, data, par = exp.s, exp.root / "data", max(1, min(exp.workers, 2))
    play_eps = math.ceil(s.play_hours * 3600 / 12.0)
    have = {k: len(list_episodes(data / k)) if (data / k).is_dir() else 0
            for k in ("play", "other_task", "expert")}
    other = s.other_task_episodes * len(OTHER_TASKS)
    demos = sum(s.real_world_demos if t in REAL_WORLD_TASKS else s.simpler_demos
                for t in exp.demo_tasks)
    arms = len(exp.policies)
    n_val = arms * len(s.select_at) * len(TARGET_TASKS) * s.val_trials
    per_model = (len(REAL_WORLD_TASKS) * len(s.scenarios) * s.real_world_trials
                  + (len(SIMPLER_TASKS) + len(SHARED_SCENE) * exp.grounding) * s.simpler_trials)
    journal = _journal(exp)

    def cost(missing_units, per_unit_s, workers=par):
        return max(0, missing_units) * per_unit_s / workers / 60.0

    rows = [
        PhaseCost("play", f"{s.play_hours:g} robot-h ({play_eps} episodes), p_object "
                  f"{s.p_object:g}", cost((play_eps - have["play"]) * 12.0,
                                         1 / r["play_robot_s_per_s"]),
                  f"{have['play']}/{play_eps} episodes"),
        PhaseCost("other_tasks", f"{len(OTHER_TASKS)} tasks x {s.other_task_episodes} attempts",
                  cost(other - have["other_task"], r["episode_s"]),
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
    rows += [
        PhaseCost("stage1", f"{s.stage1_budget}, batch {plans['stage1'].batch_size}",
                  cost(left["stage1"], r["stage1_step_s"], 1),
                  "done" if runs["stage1"] else _to_train(plans["stage1"], left["stage1"])),
        PhaseCost("policies", f"{' + '.join(exp.policies.values())}, {s.stage2_steps} steps "
                  "each, side by side", cost(sum(left[run] for run in exp.policies),
                                             r["train_step_s"]),
                  "done" if trained else "to train"),
        PhaseCost("select", f"{n_val} val episodes ({len(s.select_at)} checkpoints per policy)",
                  0.0 if journal.get("select", {}).get("done") else cost(n_val, r["episode_s"]),
                  "done" if journal.get("select", {}).get("done") else "to run"),
        PhaseCost("test", f"{(arms + 1) * per_model} test episodes ({arms + 1} models)",
                  0.0 if journal.get("test", {}).get("done") else
                  cost((arms + 1) * per_model, r["episode_s"]),
                  "done" if journal.get("test", {}).get("done") else "to run"),
    ]
    return rows


def _to_train(cfg: TrainConfig, left: int) -> str:
    """A run's plan state: to train, with the steps a resume state already holds."""
    return "to train" + (f" ({cfg.steps - left}/{cfg.steps} steps done)" if left < cfg.steps
                         else "")


def _seeded_arms(exp: Experiment) -> list[str]:
    """Every training seed's arms as the results store names them (tap_stage2@seed0, ...)."""
    return [seeded_name(arm, t) for t in exp.train_seeds for arm in exp.policies.values()]


def _seeded_plan(exp: Experiment, r: dict[str, float], n_val: int, per_model: int,
                 journal: dict) -> list[PhaseCost]:
    """The stage1 / policies / select / test rows of a plan of several training seeds: each
    seed's missing runs, selections and test episodes (the expert's once)."""
    s, par, seeds = exp.s, max(1, min(exp.workers, 2)), exp.train_seeds
    n = len(seeds)
    plans = exp.seeded_trains()
    final = {name: (Path(c.out) / "final.safetensors").is_file() for name, c in plans.items()}
    left = {name: steps_left(c) for name, c in plans.items()}
    stage1_left = [left[name] for name, done in final.items()
                   if _run(name) == "stage1" and not done]
    stage1_todo = len(stage1_left)
    n_stage1 = sum(_run(name) == "stage1" for name in final)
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
    test_models = (sum(m not in done for m in _seeded_arms(exp))
                   + (0 if tested & set(seeds) else 1))
    tested_seeds = [t for t in seeds if {seeded_name(arm, t) for arm in exp.policies.values()}
                    <= done]
    batch = exp.trains(seeds[0])["stage1"].batch_size
    return [
        PhaseCost("stage1", (f"one Stage 1 for all {n} seeds" if exp.shared_stage1 else
                             f"{n} seeds") + f" x {s.stage1_budget}, batch {batch}"
                  + (", 2 side by side" if par >= 2 and n_stage1 > 1 else ""), stage1_min,
                  (_to_train(plans["stage1"], left["stage1"]) if stage1_todo else "done")
                  if exp.shared_stage1 else f"{n - stage1_todo}/{n} seeds done"),
        PhaseCost("policies", f"{n} seeds x {arms} policies, {s.stage2_steps} steps each",
                  policy_left * r["train_step_s"] / par / 60.0,
                  f"{arms * n - runs_todo}/{arms * n} runs done"),
        PhaseCost("select", f"{n} seeds x {n_val} val episodes",
                  len(unselected) * n_val / arms * r["episode_s"] / par / 60.0,
                  f"{len(selected)}/{n} seeds done"),
        PhaseCost("test", f"{per_model * (arms * n + 1)} test episodes ({arms * n + 1} models)",
                  test_models * per_model * r["episode_s"] / par / 60.0,
                  f"{len(tested_seeds)}/{n} seeds done"),
    ]


def format_plan(rows: list[PhaseCost], rates: dict[str, float] | None = None) -> str:
    """The plan as a table, with the total."""
    lines = [f"{'phase':<12} {'work':<58} {'est. min':>8}  state"]
    lines += [f"{r.phase:<12} {r.work:<58} {r.minutes:>8.1f}  {r.state}" for r in rows]
    lines.append(f"{'total':<12} {'':<58} {sum(r.minutes for r in rows):>8.1f}")
    if rates:
        lines.append("measured here: " + ", ".join(f"{k} {v:.3g}" for k, v in rates.items()))
    return "\n".join(lines)


def run(exp: Experiment) -> dict:
    """All phases; writes experiment.json with timings, data sizes and the tables. With
    several training seeds it also holds `train_seeds`, checkpoints keyed <run>@seed<N>,
    `seed_summary` (each arm's across-seed mean, hierarchical interval and per-seed values;
    also in seeds.csv) and `paired` (McNemar of TAP vs BC per seed and pooled; paired.csv).
    With --grounding it writes the grounding table of the shared-table test episodes
    (grounding.csv) and, with several seeds, adds their paired tests to paired.csv."""
    import pandas as pd

    t0 = time.time()
    check_recipe(exp, record=True)
    report: dict = {"scale": exp.scale, "scale_config": asdict(exp.s), "seed": exp.seed,
                    "workers": exp.workers, "data": {}}
    if exp.seeded:
        report["train_seeds"] = list(exp.train_seeds)
        report["shared_stage1"] = exp.shared_stage1
    report["policies"] = exp.policies
    report["data"]["play"] = _phase(exp, "play", collect_play_phase)
    report["data"]["other_task"] = _phase(exp, "other_tasks", collect_other_tasks)
    report["data"]["expert"] = _phase(exp, "demos", collect_demos)
    paths = _phase(exp, "stage1", train_stage1)
    paths |= _phase(exp, "policies", train_policies)
    report["checkpoints"] = paths
    report["selected"] = _phase(exp, "select", select_checkpoints)
    df = _phase(exp, "test", evaluate_models, report["selected"])
    exp.timings["total_this_run"] = round(time.time() - t0, 1)
    exp.timings["total"] = round(sum(e["seconds"] for e in _journal(exp).values()), 1)  # all runs
    report["timings_s"] = exp.timings
    report["split"] = "test"
    report["simpler_table"] = simpler_table(df).round(2).to_dict(orient="records")
    report["real_world_table"] = real_world_table(df).round(2).to_dict(orient="records")
    shared = store_rows(_store(exp, "test"), df) if exp.grounding else pd.DataFrame()
    grounding = grounding_table(shared) if len(shared) else None  # traces of shared-table tests
    if grounding is not None:
        grounding.to_csv(exp.root / GROUNDING_FILE, index=False)
    if exp.seeded:
        summary, paired = seed_summary(df), paired_tables(df)
        if grounding is not None:
            paired = pd.concat([paired, grounding_paired(shared)], ignore_index=True)
        summary.to_csv(exp.root / "seeds.csv", index=False)
        paired.to_csv(exp.root / "paired.csv", index=False)
        report["seed_summary"] = summary.round(2).to_dict(orient="records")
        report["paired"] = paired.to_dict(orient="records")
    (exp.root / "experiment.json").write_text(json.dumps(report, indent=1, default=str))
    print(format_tables(df))
    if grounding is not None:
        print("\nGrounding: the shared table, where only the instruction names the target\n\n"
              + grounding_markdown(grounding))
    print(f"[experiment] this run {exp.timings['total_this_run'] / 60:.1f} min; report in "
          f"{exp.root / 'experiment.json'}")
    return report


# ----------------------------------------------------------------------------- fixtures
FIXTURE_CHECKPOINTS = {"stage1": "final", "stage2": "selected", "bc": "selected"}
# runs/<name>/<which> -> checkpoints/<name>: the policies as `select` chose them on val


FIXTURE_MODELS = {"tap_stage2": "checkpoints/stage2.safetensors",
                  "standard_bc": "checkpoints/bc.safetensors"}


# run file -> fixtures file: the comparison tables the Scaling and Perturbation pages read
# (sweep/ is where the README's `tap sweep` command writes its grid)
EXPORTED_COMPARISONS = {"data_efficiency.csv": "comparisons/data_efficiency.csv",
                        "azimuth_curve.csv": "comparisons/azimuth_curve.csv",
                        "stage1_scale.csv": "comparisons/stage1_scale.csv",
                        "sweep/sweep.csv": "sweeps/sim_sweep.csv",
                        "sweep/sweep.json": "sweeps/sim_sweep.json"}


def seed_run(exp: Experiment) -> dict:
    """What the exported seed tables were measured on: the scale's demos and steps, the
    training seeds, the arms, whether one Stage 1 was shared, whether the demos held the
    shared table's (--grounding), its until_r2 rule (None: a fixed
    step count), the steps each Stage 1 trained (its final checkpoint's), the Stage 1
    weights' digests (one with --shared-stage1) and the data's seed and p_object (what
    `seeds.pool_runs` checks beside the recipe)."""
    from tap_core import checkpoint

    stage1 = [Path(c.out) / "final.safetensors" for n, c in exp.seeded_trains().items()
              if _run(n) == "stage1"]
    return {"scale": exp.scale, "data_seed": exp.seed, "p_object": exp.s.p_object,
            "real_world_demos": exp.s.real_world_demos,
            "simpler_demos": exp.s.simpler_demos, "stage1_steps": exp.s.stage1_steps,
            "stage2_steps": exp.s.stage2_steps, "train_seeds": list(exp.train_seeds),
            "shared_stage1": exp.shared_stage1, "arms": list(exp.policies.values()),
            "grounding": exp.grounding,
            "stage1_until_r2": exp.s.stage1.get("until_r2"),
            "stage1_trained_steps": [int(checkpoint.read_sidecar(p)["provenance"]["step"])
                                     for p in stage1],
            "stage1_sha256": sorted({checkpoint.read_sidecar(p)["weights_sha256"]
                                     for p in stage1})}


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
    files = [f for row in con.execute("SELECT video, trace FROM episodes") for f in row if f]
    con.close()
    shutil.rmtree(dest / "eval", ignore_errors=True)
    for rel in files:  # only the stored rows' videos and traces (not val's or the sweeps')
        for src_file in (root / rel).parent.glob(f"{Path(rel).stem}.*"):  # .npz with its .json
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src_file, (dest / rel).parent / src_file.name)


def export_fixtures(exp: Experiment, dest: Path, episodes_per_source: int = 1,
                    pool_with: str | None = None) -> None:
    """Copy checkpoints, the results store with its videos and traces, a few episodes of
    each data source and the report into `dest` (what the pages show out of the box). The
    fixtures hold one training run: an experiment of several training seeds exports its seed
    tables (seeds.csv, paired.csv, grounding.csv where --grounding made one, with seeds.json:
    the run) into `dest`/comparisons/seeds/<run folder's name>/ and nothing else; with
    `pool_with` (the name of a run exported there before, of the same recipe with other
    training seeds) they are pooled into that run's folder instead (`seeds.add_part`)."""

    from tap_core import checkpoint
    from tap_core.data.episode import list_episodes, read_meta

    if exp.seeded:
        missing = [f for f in SEED_TABLES if not (exp.root / f).is_file()]
        if missing:
            raise ConfigError(f"{exp.root} has no {', '.join(missing)} yet: run its test phase")
        runs = dest / "comparisons" / SEED_RUNS_DIR
        if pool_with is not None:
            return _export_pooled(exp, runs, pool_with)
        copied = _write_seed_tables(exp, runs / exp.root.name)
        print(f"[experiment] {', '.join(copied)} of {len(exp.train_seeds)} training "
              f"seeds exported to {runs / exp.root.name} (the Scaling page lists every run "
              "there)")
        return
    dest.mkdir(parents=True, exist_ok=True)
    for name, which in FIXTURE_CHECKPOINTS.items():
        weights, sidecar = checkpoint.paths(exp.root / "runs" / name / which)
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
    for src, rel in EXPORTED_COMPARISONS.items():  # the comparisons that were run
        if (exp.root / src).is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(exp.root / src, dest / rel)
    print(f"[experiment] fixtures exported to {dest}: {sorted(picked)}")


def _write_seed_tables(exp: Experiment, folder: Path) -> list[str]:
    """What a seeded export holds, written into `folder`: the seed tables, grounding.csv where
    this run made one with --grounding (not a table an earlier run left), every test
    episode's outcome (`seed_episodes`: what pooling reads) and seeds.json. Returns the
    tables' names."""
    folder.mkdir(parents=True, exist_ok=True)
    copied = list(SEED_TABLES)
    if exp.grounding and (exp.root / GROUNDING_FILE).is_file():
        copied.append(GROUNDING_FILE)
    for name in copied:
        shutil.copy2(exp.root / name, folder / name)
    seed_episodes(exp).to_csv(folder / SEED_EPISODES, index=False)
    (folder / SEED_RUN).write_text(json.dumps(seed_run(exp), indent=1))
    return [*copied, SEED_EPISODES]


def seed_episodes(exp: Experiment):
    """The outcome of every test episode the seed tables count (EPISODE_COLUMNS): each
    training seed's arms and the expert, on the real-world tasks and the SIMPLER four."""
    from tap_core.store import read_results

    names = set(_seeded_arms(exp)) | {EXPERT}
    df = read_results(_store(exp, "test"))
    df = df[(df["split"] == "test") & df["model"].isin(names)
            & df["task"].isin(TARGET_TASKS)]
    return df[list(EPISODE_COLUMNS)].sort_values(["model", "task", "scenario", "seed"])


def _export_pooled(exp: Experiment, runs: Path, pool_with: str) -> None:
    """The seed tables of `exp` pooled into the exported run runs/`pool_with`."""
    import tempfile

    from tap_core.scaling import seeds

    if not seeds.PART_NAME.fullmatch(pool_with):  # a folder of `runs`, never a path out of it
        raise ConfigError(f"--pool-with {pool_with!r}: no exported seed run of that name in "
                          f"{runs}")
    with tempfile.TemporaryDirectory() as tmp:
        part = Path(tmp) / exp.root.name
        _write_seed_tables(exp, part)
        try:
            pooled = seeds.add_part(runs / pool_with, part)
        except AnalysisError as err:
            raise ConfigError(f"--pool-with {pool_with}: {err}") from err
    print(f"[experiment] the seed tables of {exp.root.name} pooled into {runs / pool_with}: "
          f"training seeds {', '.join(map(str, pooled['train_seeds']))} "
          f"({seeds.POOL_NOTE})")
