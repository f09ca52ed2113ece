"""Evaluation with the paper's protocol.

Every (model, task, scenario, trial) is one episode from a fixed seed (`seed +
trial`), so every model meets identical initial states. Per episode: success
(entire), partial, steps, final object poses, an automatic failure suggestion,
a per-step trace and an H.264 video (kept at least for failures). Rows go to the
results store (`LabelStore`); episodes already there are not run again, so an
interrupted evaluation resumes.
"""

from __future__ import annotations

import argparse
import hashlib
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from statsmodels.stats.proportion import proportion_confint
from tqdm import tqdm

from tap_core.errors import ConfigError, TapError
from tap_core.parallel import process_pool

EXPERT = "expert"  # the scripted expert, evaluated like a model (the ceiling)
KEEP_VIDEOS = ("failures", "all", "none")
SIMPLER_TASKS = ("put_spoon_on_towel", "put_carrot_on_plate", "stack_green_on_yellow",
                 "put_eggplant_in_basket")
REAL_WORLD_TASKS = ("put_carrot_on_plate", "push_pumpkin_left")
PAPER_SCENARIOS = ("standard", "initial_state", "distractors", "background", "viewpoint")


@dataclass
class EvalConfig:
    """One evaluation run."""

    models: dict[str, str]  # model name -> checkpoint path, or "expert"
    tasks: list[str]  # registered task names
    scenarios: list[str] = field(default_factory=lambda: ["standard"])  # SCENARIOS names
    trials: int = 20  # episodes per (model, task, scenario)
    workers: int = 2  # worker processes
    seed: int = 1000  # trial i uses seed + i, for every model
    store_url: str | None = None  # results store (default: the workspace's SQLite file)
    video_dir: str | None = None  # where videos and traces go (default: beside the store)
    keep_videos: str = "failures"  # failures | all | none
    overrides: dict[str, dict] = field(default_factory=dict)  # scenario -> Perturbation edits

    def __post_init__(self) -> None:
        from tap_core.sim import SCENARIOS, TASKS

        if not self.models:
            raise ConfigError("give at least one checkpoint (or 'expert') to evaluate")
        unknown = [t for t in self.tasks if t not in TASKS]
        if unknown or not self.tasks:
            raise ConfigError(f"unknown tasks {unknown}; registered: {sorted(TASKS)}")
        bad = [s for s in self.scenarios if s not in SCENARIOS and s not in self.overrides]
        if bad or not self.scenarios:
            raise ConfigError(f"unknown scenarios {bad}; known: {sorted(SCENARIOS)}")
        if self.trials < 1 or self.workers < 1:
            raise ConfigError(f"trials and workers must be >= 1, got {self.trials}, "
                              f"{self.workers}")
        if self.keep_videos not in KEEP_VIDEOS:
            raise ConfigError(f"keep_videos must be one of {KEEP_VIDEOS}")
        for name, path in self.models.items():
            if path != EXPERT and not Path(path).with_suffix(".safetensors").is_file():
                raise ConfigError(f"model {name!r}: no checkpoint at {path}")


@dataclass
class Job:
    """One evaluation episode."""

    model: str
    checkpoint: str
    task: str
    scenario: str
    trial: int
    seed: int
    perturbation: dict  # Perturbation fields (JSON-able), so a worker rebuilds it exactly
    uid: str


# ----------------------------------------------------------------------------- agents
class PolicyAgent:
    """A Stage 2 / BC checkpoint acting on (frame, instruction)."""

    def __init__(self, path: str):
        import torch

        from tap_core import checkpoint

        self.policy = checkpoint.load(path)
        if self.policy.stage != "behavior_cloning":
            raise ConfigError(f"{path} is a {self.policy.stage} checkpoint; only Stage 2 / "
                              "behaviour-cloning checkpoints act from an instruction")
        self.torch = torch

    def reset(self, env) -> None:
        self.instruction = env.instruction

    def act(self, obs) -> np.ndarray:
        from tap_core.model import frames_to_tensor

        with self.torch.no_grad():
            action = self.policy.predict(frames_to_tensor(obs.rgb), instruction=[self.instruction])
        return action[0].numpy().astype(np.float64)


class ExpertAgent:
    """The task's scripted expert (the ceiling)."""

    def reset(self, env) -> None:
        from tap_core.sim import make_expert

        self.expert = make_expert(env)

    def act(self, obs) -> np.ndarray:
        return self.expert.act(obs)


def make_agent(path: str):
    return ExpertAgent() if path == EXPERT else PolicyAgent(path)


@dataclass
class Rollout:
    """What one episode produced."""

    frames: np.ndarray  # (T+1, H, W, 3) uint8
    actions: np.ndarray  # (T, 7)
    trace: Any  # tap_core.analysis.trace.Trace
    success: bool
    partial: bool
    final_poses: dict[str, list[float]]


def rollout(env, agent, seed: int, on_step: Callable[[int, int], None] | None = None) -> Rollout:
    """Run one episode of `agent` in `env` from reset(seed) to the task's step limit."""
    from tap_core.analysis.trace import TraceRecorder

    obs = env.reset(seed=seed)
    agent.reset(env)
    recorder = TraceRecorder(env.task.name, env.instruction, env.cfg.control_hz)
    recorder.start(env.diagnostics())
    frames, actions, info = [obs.rgb], [], None
    for t in range(env.max_steps):
        action = agent.act(obs)
        obs, info = env.step(action)
        frames.append(obs.rgb)
        actions.append(action)
        recorder.step(action, info.diagnostics)
        if on_step:
            on_step(t + 1, env.max_steps)
        if info.done:
            break
    poses = {k: np.round(v, 4).tolist() for k, v in info.diagnostics["object_pos"].items()}
    return Rollout(np.stack(frames), np.array(actions), recorder.finish(seed=seed),
                   bool(info.success), bool(info.partial), poses)


# ----------------------------------------------------------------------------- workers
_AGENTS: dict[str, Any] = {}
_ENVS: dict[tuple, Any] = {}


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)  # one process per core: no thread oversubscription


def run_job(job: Job, out_dir: str, keep_videos: str) -> dict[str, Any]:
    """Run one job in this process; returns the row for the results store."""
    from tap_core.sim import make_env
    from tap_core.sim.perturb import Perturbation

    if job.checkpoint not in _AGENTS:
        _AGENTS[job.checkpoint] = make_agent(job.checkpoint)
    # one env per thread: an EGL context is current in the thread that made it
    key = (threading.get_ident(), job.task, repr(sorted(job.perturbation.items())))
    if key not in _ENVS:
        _ENVS[key] = make_env(job.task, Perturbation(**job.perturbation), seed=job.seed)
    t0 = time.perf_counter()
    result = rollout(_ENVS[key], _AGENTS[job.checkpoint], job.seed)
    return record(job, result, out_dir, keep_videos,
                  {"wall_s": round(time.perf_counter() - t0, 2)})


def record(job: Job, result: Rollout, out_dir: str | Path, keep_videos: str = "failures",
           extras: dict | None = None) -> dict[str, Any]:
    """Save a rollout's trace (and video, per keep_videos) under out_dir; returns its
    results-store row. Paths are relative to out_dir's parent (the store's folder)."""
    from tap_core.analysis.suggest import suggest
    from tap_core.analysis.trace import save_trace
    from tap_core.video import write_mp4

    out, root = Path(out_dir), Path(out_dir).parent
    stem = f"{job.model}/{job.task}/{job.scenario}/trial{job.trial:03d}-{job.uid[:8]}"
    trace_path = save_trace(result.trace, out / "traces" / f"{stem}.npz")
    video = None
    if keep_videos == "all" or (keep_videos == "failures" and not result.success):
        video = write_mp4(out / "videos" / f"{stem}.mp4", result.frames)
    return dict(
        uid=job.uid, model=job.model, checkpoint=job.checkpoint, task=job.task,
        scenario=job.scenario, seed=job.seed, trial=job.trial, success=result.success,
        partial=result.partial, steps=len(result.actions), instruction=result.trace.instruction,
        video=None if video is None else str(video.relative_to(root)),
        trace=str(Path(trace_path).relative_to(root)),
        suggestion=None if result.success else suggest(result.trace).to_dict(),
        extras={"final_poses": result.final_poses, "perturbation": job.perturbation,
                **(extras or {})},
    )


# ----------------------------------------------------------------------------- planning
def perturbation_for(cfg: EvalConfig, scenario: str, trial: int):
    from tap_core.sim import scenario_perturbation
    from tap_core.sim.perturb import Perturbation

    if scenario in cfg.overrides:
        return Perturbation(**cfg.overrides[scenario])
    return scenario_perturbation(scenario, trial)


def _fingerprint(path: str) -> str:
    if path == EXPERT:
        return EXPERT
    with open(Path(path).with_suffix(".safetensors"), "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()[:16]


def content_uid(*parts) -> str:
    """Results-store uid of a run: a hash of everything that determines its outcome."""
    return hashlib.sha256("|".join(map(str, parts)).encode()).hexdigest()[:24]


def model_name(path: str | Path) -> str:
    """A checkpoint's default model name: its stem, or its folder's name for `final`."""
    p = Path(path)
    return p.parent.name if p.stem == "final" and p.parent.name else p.stem


def plan_jobs(cfg: EvalConfig) -> list[Job]:
    """Every episode of the protocol, with a uid that names what it measures."""
    jobs = []
    prints = {name: _fingerprint(path) for name, path in cfg.models.items()}
    for name, path in cfg.models.items():
        for task in cfg.tasks:
            for scenario in cfg.scenarios:
                for trial in range(cfg.trials):
                    pert = asdict(perturbation_for(cfg, scenario, trial))
                    seed = cfg.seed + trial
                    uid = content_uid(prints[name], task, scenario, trial, seed,
                                      sorted(pert.items()))
                    jobs.append(Job(name, path, task, scenario, trial, seed, pert, uid))
    return jobs


# ----------------------------------------------------------------------------- running
def evaluate(cfg: EvalConfig, progress: bool = True,
             on_progress: Callable[[int, int], None] | None = None,
             should_stop: Callable[[], bool] | None = None,
             execute: Callable[..., Iterable[dict[str, Any]]] | None = None) -> pd.DataFrame:
    """Run every episode not yet in the store; returns all rows of this protocol.

    `on_progress(done, total)` and `should_stop()` let a page show progress and
    cancel; finished episodes are stored as they complete, so a cancelled or
    interrupted run resumes where it stopped. `execute(todo, out_dir, cfg, should_stop)`
    runs the missing jobs and yields their rows (default: `cfg.workers` local processes)."""
    from tap_core.analysis.labels import LabelStore
    from tap_core.workspace import default_db_url

    store = LabelStore(cfg.store_url or default_db_url())
    jobs = plan_jobs(cfg)
    todo = [j for j in jobs if store.episode_by_uid(j.uid) is None]
    if progress:
        print(f"[evaluate] {len(jobs)} episodes, {len(jobs) - len(todo)} already in the store, "
              f"{len(todo)} to run with {cfg.workers} workers")
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), disable=not progress,
               desc="evaluate", dynamic_ncols=True)
    done = len(jobs) - len(todo)
    for row in (execute or _execute)(todo, video_root(cfg), cfg, should_stop):
        store.add_episode(**row)
        done += 1
        bar.update()
        if on_progress:
            on_progress(done, len(jobs))
    bar.close()
    try:
        return rows_of(store, jobs)
    finally:
        store.close()


def video_root(cfg: EvalConfig) -> str:
    """Where the videos and traces of `cfg` go: its video_dir, else beside its store."""
    from tap_core.workspace import workspace_dir

    return cfg.video_dir or str(_store_folder(cfg.store_url) or workspace_dir() / "eval")


def rows_of(store, jobs: Iterable[Job]) -> pd.DataFrame:
    """The stored rows of these jobs."""
    results = store.results()
    if not len(results):
        return results
    return results[results["uid"].isin({j.uid for j in jobs})].reset_index(drop=True)


def _store_folder(url: str | None) -> Path | None:
    if url and url.startswith("sqlite:///"):
        return Path(url[len("sqlite:///"):]).resolve().parent / "eval"
    return None


def _execute(jobs: list[Job], out_dir: str, cfg: EvalConfig,
             should_stop: Callable[[], bool] | None) -> Iterable[dict[str, Any]]:
    """Rows of finished jobs as they complete (in-process when workers == 1)."""
    if cfg.workers == 1 or len(jobs) <= 1:
        for job in jobs:
            if should_stop and should_stop():
                return
            yield run_job(job, out_dir, cfg.keep_videos)
        return
    # one job per task: workers keep their agents and envs cached across jobs anyway,
    # and a cancel then stops within one episode
    with process_pool(cfg.workers, initializer=_init_worker) as pool:
        futures = [pool.submit(run_job, j, out_dir, cfg.keep_videos) for j in jobs]
        for future in as_completed(futures):
            if should_stop and should_stop():
                for f in futures:
                    f.cancel()
                return
            yield future.result()


# ----------------------------------------------------------------------------- tables
def wilson(successes: int, trials: int) -> tuple[float, float]:
    """Wilson 95% interval of a success rate, in percent."""
    if trials == 0:
        return (float("nan"), float("nan"))
    low, high = proportion_confint(successes, trials, alpha=0.05, method="wilson")
    return 100 * low, 100 * high


def rate_table(df: pd.DataFrame, by: list[str], column: str = "success") -> pd.DataFrame:
    """Success rate (percent) with Wilson 95% interval and counts per group."""
    rows = []
    for key, group in df.groupby(by, sort=False):
        k, n = int(group[column].sum()), len(group)
        low, high = wilson(k, n)
        rows.append({**dict(zip(by, key if isinstance(key, tuple) else (key,), strict=True)),
                     "rate": 100 * k / n, "ci_low": low, "ci_high": high, "successes": k,
                     "trials": n})
    return pd.DataFrame(rows)


def simpler_table(df: pd.DataFrame) -> pd.DataFrame:
    """The paper's SIMPLER layout: per task Partial / Entire, then Avg-P, Avg-E, Avg-All."""
    df = df[df["task"].isin(SIMPLER_TASKS) & (df["scenario"] == "standard")]
    rows = []
    for model, group in df.groupby("model", sort=False):
        row: dict[str, Any] = {"model": model}
        parts, entires = [], []
        for task in SIMPLER_TASKS:
            g = group[group["task"] == task]
            if g.empty:
                continue
            short = _SHORT[task]
            row[f"{short}_partial"] = 100 * g["partial"].mean()
            row[f"{short}_entire"] = 100 * g["success"].mean()
            parts.append(row[f"{short}_partial"])
            entires.append(row[f"{short}_entire"])
        if parts:
            row["avg_partial"] = float(np.mean(parts))
            row["avg_entire"] = float(np.mean(entires))
            row["avg_all"] = float(np.mean(parts + entires))
            row["trials_per_task"] = int(group.groupby("task").size().min())
        rows.append(row)
    return pd.DataFrame(rows)


def real_world_table(df: pd.DataFrame) -> pd.DataFrame:
    """The paper's real-world layout: success per task and scenario with Wilson intervals."""
    df = df[df["task"].isin(REAL_WORLD_TASKS)]
    return rate_table(df, ["task", "scenario", "model"])


_SHORT = {"put_spoon_on_towel": "spoon", "put_carrot_on_plate": "carrot",
          "stack_green_on_yellow": "blocks", "put_eggplant_in_basket": "eggplant"}


def format_tables(df: pd.DataFrame) -> str:
    """Both tables as text for the CLI."""
    parts = []
    sim = simpler_table(df)
    if not sim.empty and "avg_all" in sim:
        parts.append("SIMPLER layout (percent):\n" + sim.round(1).to_string(index=False))
    real = real_world_table(df)
    if not real.empty:
        real = real.assign(interval=[f"[{lo:.0f}, {hi:.0f}]" for lo, hi in
                                     zip(real.ci_low, real.ci_high, strict=True)])
        parts.append("Real-world layout (success %, Wilson 95%):\n" + real[
            ["task", "scenario", "model", "rate", "interval", "trials"]].round(1).to_string(
            index=False))
    other = rate_table(df, ["task", "scenario", "model"]) if not parts else None
    if other is not None and not other.empty:
        parts.append(other.round(1).to_string(index=False))
    return "\n\n".join(parts)


# ----------------------------------------------------------------------------- CLI
def parse_models(specs: list[str]) -> dict[str, str]:
    """`NAME=PATH`, `PATH` (named after the checkpoint) or `expert`."""
    models: dict[str, str] = {}
    for spec in specs:
        if spec == EXPERT:
            name, path = EXPERT, EXPERT
        elif "=" in spec:
            name, path = spec.split("=", 1)
        else:
            name, path = model_name(spec), spec
        if name in models:
            raise ConfigError(f"two models are named {name!r}; use NAME=PATH to tell them apart")
        models[name] = path if path == EXPERT else str(Path(path).with_suffix(".safetensors"))
    return models


def _cmd(args: argparse.Namespace) -> int:
    overrides = {}
    scenarios = list(args.scenarios)
    if args.sweep:
        from tap_core.analysis.robustness import parse_sweep

        overrides = parse_sweep(args.sweep)
        scenarios = list(overrides)
    cfg = EvalConfig(models=parse_models(args.checkpoint), tasks=args.tasks, scenarios=scenarios,
                     trials=args.trials, workers=args.workers, seed=args.seed,
                     store_url=args.store, video_dir=args.video_dir,
                     keep_videos=args.keep_videos, overrides=overrides)
    if args.ray:
        from tap_core.analysis.robustness import evaluate_with_ray

        df = evaluate_with_ray(cfg, args.ray)
    else:
        df = evaluate(cfg)
    print(format_tables(df))
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="roll out checkpoints under scenarios; store results")
    p.add_argument("--checkpoint", nargs="+", required=True,
                   help="checkpoints (NAME=PATH or PATH) and/or 'expert'")
    p.add_argument("--tasks", nargs="+", default=list(REAL_WORLD_TASKS))
    p.add_argument("--scenarios", nargs="+", default=["standard"],
                   help=f"scenario presets, e.g. {' '.join(PAPER_SCENARIOS)}")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=1000, help="trial i uses seed + i")
    p.add_argument("--store", help="SQLAlchemy URL of the results store (default: workspace)")
    p.add_argument("--video-dir", help="folder for videos and traces")
    p.add_argument("--keep-videos", choices=KEEP_VIDEOS, default="failures")
    p.add_argument("--sweep", help="grid over one dimension, e.g. camera.azimuth=-30:30:10")
    p.add_argument("--ray", metavar="ADDRESS", help="run trials as Ray tasks on this cluster")
    p.set_defaults(func=_cmd)


# ----------------------------------------------------------------------------- bench
def bench(args: argparse.Namespace) -> dict[str, float]:
    """eval.episodes_per_min with N workers (scripted expert on carrot + pumpkin) and the
    projected wall time of the real-world protocol (2 tasks x 5 scenarios x 20 x 2 models)."""
    import tempfile

    from tap_core.workspace import workspace_dir

    ckpt = _bench_checkpoint(workspace_dir())
    trials = 2 if args.quick else 4
    with tempfile.TemporaryDirectory() as tmp:
        cfg = EvalConfig(models={"bench": ckpt or EXPERT}, tasks=list(REAL_WORLD_TASKS),
                         trials=trials * args.workers, workers=args.workers,
                         store_url=f"sqlite:///{tmp}/bench.db", video_dir=tmp,
                         keep_videos="failures")
        t0 = time.perf_counter()
        df = evaluate(cfg, progress=False)
        minutes = (time.perf_counter() - t0) / 60
    per_min = len(df) / minutes
    return {
        "eval.episodes_per_min": per_min,
        "eval.workers": float(args.workers),
        "eval.uses_checkpoint": float(ckpt is not None),
        "eval.real_world_protocol_min": 2 * 5 * 20 * 2 / per_min,
    }


def _bench_checkpoint(root: Path) -> str | None:
    for path in sorted(root.glob("checkpoints/*.safetensors")):
        try:
            from tap_core import checkpoint

            if checkpoint.read_sidecar(path)["stage"] == "behavior_cloning":
                return str(path)
        except TapError:
            continue
    return None
