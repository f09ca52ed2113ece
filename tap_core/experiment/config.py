"""What one experiment is: its scale (how much of everything), its phases, its arms and the
training runs they make, and where its rows are stored."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import sqlalchemy as sa
import tyro

from tap_core.errors import ConfigError
from tap_core.evaluation.protocol import PAPER_SCENARIOS, REAL_WORLD_TASKS, SIMPLER_TASKS
from tap_core.evaluation.tables import BC, PHI_ONLY, TAP, seeded_name
from tap_core.model import Stage
from tap_core.sim import SHARED_SCENE
from tap_core.train import TrainConfig

TARGET_TASKS = tuple(dict.fromkeys(REAL_WORLD_TASKS + SIMPLER_TASKS))


PHASES = ("play", "other_tasks", "demos", "stage1", "policies", "select", "test")
SEEDED_PHASES = ("stage1", "policies", "select", "test")  # the phases of each training seed


POLICY_MODELS = {"stage2": TAP, "bc": BC}  # run -> results-store name
PHI_ONLY_RUN = {"stage2_phi": PHI_ONLY}  # --phi-only's arm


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

    def train_config(self, **fields) -> TrainConfig:
        """A TrainConfig of this scale's training settings, with `fields` (stage, data, out,
        steps...)."""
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
# the cluster tests' scale: smoke with one real-world scenario and one candidate checkpoint (the
# final one), so a run on a 2-CPU cluster takes about half of smoke's episodes, and a Stage 1
# of 60 steps (checkpoints every 10), long enough to kill its node after the first one
SCALES["cluster_smoke"] = replace(SCALES["smoke"], scenarios=("standard",), select_at=(1.0,),
                                  stage1_steps=60)
# the scarce regime with a Stage 1 that solves its objective first: trained until its
# validation R² (held-out play episodes) of dx, dy and dz each reaches 0.8, checked every 1,000
# steps, at most 40,000 steps; the rest (data, Stage 2 / BC recipe, trials) is the scarce scale's
SCALES["scarce_r2"] = replace(SCALES["scarce"], stage1_steps=40000,
                              stage1={"until_r2": 0.8, "eval_every": 1000})


def database_url(base: str, name: str) -> str:
    """The PostgreSQL database of results store `name` (the SQLite run's results-<name>.db):
    "test" is `base` itself, others are <database>_<name> on the same server."""
    if name == "test":
        return base
    url = sa.make_url(base)
    suffix = "".join(c if c.isalnum() else "_" for c in name.lower())
    return url.set(database=f"{url.database}_{suffix}").render_as_string(hide_password=False)


def unseeded_name(name: str) -> str:
    """The run of a seeded plan's name (the inverse of `seeded_name`): stage2@seed1 -> stage2."""
    return name.split("@")[0]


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
    ray: str | None = None
    """run every phase as Ray tasks on the cluster at this address (`auto`: the one `ray start`
    made here; `local`: start one on this machine); needs --store (PostgreSQL); without
    --shared-dir the files travel through Ray's object store"""
    shared_dir: str | None = None
    """with --ray: a folder every node mounts at this path; the experiment's folder (--out) is
    inside it (a relative --out is taken there). Unset: the driver's --out holds the files,
    shipped to and from the tasks through Ray's object store"""
    store: str | None = None
    """results store URL (PostgreSQL: postgresql+psycopg://user@host/db; the val and comparison
    rows go to databases <db>_<name> on that server); unset: the SQLite files in --out"""
    train_cpus: float = 1.0  # with --ray: CPUs each training run's task reserves
    timings: tyro.conf.Suppress[dict[str, float]] = field(default_factory=dict)
    """seconds per phase, filled in by run_experiment()"""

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
        self._check_cluster()

    def _check_cluster(self) -> None:
        """Refuse a store or a folder the cluster's nodes cannot share; with --ray, --out
        becomes an absolute path inside --shared-dir."""
        if self.store is not None and not self.store.startswith("postgresql"):
            raise ConfigError(f"--store {self.store.split('://')[0]}://...: --store takes a "
                              "PostgreSQL URL (postgresql+psycopg://user@host/db); for SQLite "
                              "leave it out (the results-*.db files in --out)")
        if self.ray is None:
            if self.shared_dir is not None:
                raise ConfigError("--shared-dir is the cluster's shared folder: give --ray too")
            return
        if self.store is None:
            raise ConfigError("--ray: a SQLite results store cannot take the rows of a "
                              "cluster (one file on one node): give --store "
                              "postgresql+psycopg://user@host/db")
        if self.train_cpus <= 0:
            raise ConfigError(f"--train-cpus must be > 0, got {self.train_cpus}")
        if self.shared_dir is None:  # the files travel through Ray's object store
            self.out = str(Path(self.out).resolve())
            return
        shared = Path(self.shared_dir).resolve()
        out = Path(self.out) if Path(self.out).is_absolute() else shared / self.out
        if shared != out.resolve() and shared not in out.resolve().parents:
            raise ConfigError(f"--out {self.out} is not inside --shared-dir {shared}: the "
                              "nodes would not see its files")
        self.out = str(out.resolve())

    @property
    def scale_config(self) -> Scale:
        """The scale's settings, with --p-object's in place of its own."""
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
        scale = self.scale_config
        policy = dict(data=[str(data / "expert")], steps=scale.stage2_steps, seed=seed)
        stage1 = str(stage1_runs / "stage1" / "final.safetensors")
        plans = {
            "stage1": scale.train_config(stage=Stage.INVERSE_DYNAMICS,
                                         out=str(stage1_runs / "stage1"),
                                         data=[str(data / "play"), str(data / "other_task")],
                                         steps=scale.stage1_steps, seed=stage1_seed,
                                         **scale.stage1),
            "stage2": scale.train_config(stage=Stage.BEHAVIOR_CLONING, out=str(runs / "stage2"),
                                         init_from=stage1, **policy),
            "bc": scale.train_config(stage=Stage.BEHAVIOR_CLONING, out=str(runs / "bc"),
                                     **policy),
        }
        if self.phi_only:
            plans["stage2_phi"] = scale.train_config(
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

    def seeded_arms(self) -> list[str]:
        """Every training seed's arms as the results store names them (tap_stage2@seed0, ...)."""
        return [seeded_name(arm, t) for t in self.train_seeds for arm in self.policies.values()]

    def single_seed(self, what: str) -> None:
        """Refuse `what` for an experiment of several training seeds (it reads one run)."""
        if self.seeded:
            raise ConfigError(f"{what} reads the single training run; this experiment has "
                              f"--train-seeds {' '.join(map(str, self.train_seeds))}: run it "
                              "on an experiment without --train-seeds")

    def store_url(self, name: str) -> str:
        """results.db holds the default's test rows (what the pages show); val rows and the
        comparisons' rows go to results-<name>.db beside it."""
        if self.store is not None:  # each SQLite file's rows in a database of that server
            return database_url(self.store, name)
        file = "results.db" if name == "test" else f"results-{name}.db"
        return f"sqlite:///{(self.root / file).resolve()}"
