"""`tap collect`: random play (Algorithm 1) and scripted-expert demonstrations on disk.

Both collectors are resumable (episode names are a function of the seed and the
episode index; episodes already on disk are skipped), run over worker processes
(each makes its own environment) and show tqdm progress bars.

- `tap collect play --hours H --out DIR --workers N [--seed S]`: random play, executed
  and recorded at 25 Hz, stored at 5 Hz (source "play", no instruction). Play runs
  in sessions of N = PlayConfig.reset_every episodes; each session starts with an
  object reset (shuffle, add or remove) and its episodes follow one another
  without a reset, as the paper's robot played between human resets.
- `tap collect expert --task T --episodes N --out DIR [--scenario S] [--seed S]
  [--noise X] [--source other_task]`: N successful scripted demonstrations. Failed
  attempts are counted, listed in DIR/failed_attempts.json (so a rerun does not
  retry them) and reported; `--keep-failed` stores them too. With
  `--source other_task` the demos are saved without instruction and failed attempts
  are kept (task-irrelevant data for Stage 1: the paper repurposes discarded off-task
  trajectories). Target-task demos stay in the standard scene; `collect_expert(...,
  visuals="train")` renders each task-irrelevant attempt under a draw of the train pool.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import json
import math
import multiprocessing as mp
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from tap_core.constants import IMAGE_SIZE
from tap_core.data import play
from tap_core.data.episode import (
    EPISODES_DIR,
    Episode,
    episode_exists,
    read_meta,
    write_episode,
)
from tap_core.data.play import plan_object_resets, play_episode_name
from tap_core.data.record import record_episode
from tap_core.errors import ConfigError
from tap_core.parallel import neutral_main, process_pool, start_pool
from tap_core.seeding import derive_seed
from tap_core.sim import (
    SCENARIOS,
    SHARED_SCENE,
    TASKS,
    Perturbation,
    make_env,
    make_expert,
    sample_visuals,
    scenario_perturbation,
)
from tap_core.sim.visuals import POOLS as VISUAL_POOLS
from tap_core.sim.visuals import Visuals

FAILED_LEDGER = "failed_attempts.json"


# steps recorded after the expert finishes, so that policies learn to stop once done
# (SIMPLER judges success at the last step of a fixed-length episode)
IDLE_TAIL_STEPS = 5


# ---------------------------------------------------------------- worker pool
_SPREAD: tuple[Callable, Callable] | None = None  # set by spread_over: (sessions, attempts)


@contextlib.contextmanager
def spread_over(sessions: Callable, attempts: Callable) -> Iterator[None]:
    """Within the block, collection hands its play sessions to `sessions` (run_pool's
    signature) and its expert attempts to `attempts` (run_attempts'): a cluster's tasks in
    place of this machine's processes (tap_core.experiment.cluster)."""
    global _SPREAD
    saved, _SPREAD = _SPREAD, (sessions, attempts)
    try:
        yield
    finally:
        _SPREAD = saved


def run_pool(
    fn: Callable[..., Any],
    jobs: Iterable[tuple],
    workers: int,
    total: int,
    desc: str,
    on_result: Callable[[Any], int] | None = None,
) -> list[Any]:
    """Run fn(*job, progress_queue) for each job over `workers` spawned processes.

    Workers put 1 on the queue per finished unit (an episode); the bar advances by
    those. With workers == 1 everything runs in this process (no spawn cost)."""
    jobs = list(jobs)
    results: list[Any] = []
    with tqdm(total=total, desc=desc, unit="ep", dynamic_ncols=True) as bar:
        if workers <= 1:
            tick = _InlineQueue(bar)
            for job in jobs:
                results.append(fn(*job, tick))
            return results
        ctx = mp.get_context("spawn")
        with neutral_main():
            manager = ctx.Manager()
        with manager:
            queue = manager.Queue()
            with process_pool(workers) as pool:
                pending = {pool.submit(fn, *job, queue) for job in jobs}
                while pending:
                    done, pending = cf.wait(pending, timeout=0.5)
                    _drain(queue, bar)
                    for fut in done:
                        results.append(fut.result())
                _drain(queue, bar)
    return results


class _InlineQueue:
    """Stands in for the progress queue when running in this process."""

    def __init__(self, bar: tqdm) -> None:
        self.bar = bar

    def put(self, n: int) -> None:
        self.bar.update(n)


def _drain(queue: Any, bar: tqdm) -> None:
    while True:
        try:
            bar.update(queue.get_nowait())
        except Exception:  # queue.Empty from the manager proxy
            return


# ---------------------------------------------------------------- play
@dataclass
class PlayJob:
    """One play session: N episodes after one object reset, in one environment."""

    session: int  # session index
    task: str  # scene the session plays in
    extra_objects: int  # distractor objects added by the reset
    reset_kind: str  # shuffle | add | remove
    first_episode: int  # global index of its first episode
    num_episodes: int  # episodes in this session


def plan_play(hours: float, seed: int, cfg: play.PlayConfig, scenes: list[str]) -> list[PlayJob]:
    """Sessions covering `hours` of robot time, with their scene and object reset."""
    if not (math.isfinite(hours) and hours > 0):
        raise ConfigError(f"--hours must be a positive number, got {hours}")
    if not scenes:
        raise ConfigError("no scene to play in: the sim registers no task with objects")
    total = max(1, math.ceil(hours * 3600.0 / cfg.episode_seconds))
    sessions = math.ceil(total / cfg.reset_every)
    resets = plan_object_resets(sessions, np.random.default_rng(derive_seed(seed, 7)))
    jobs = []
    for s, (kind, extra) in enumerate(resets):
        first = s * cfg.reset_every
        jobs.append(PlayJob(s, scenes[s % len(scenes)], extra, kind, first,
                            min(cfg.reset_every, total - first)))
    return jobs


def collect_play(
    hours: float, out: Path, workers: int, seed: int = 0, cfg: Any = None
) -> dict[str, Any]:
    """Generate `hours` of random play under `out`; returns a summary (contact share, ...)."""
    cfg = cfg or play.PlayConfig()
    jobs = plan_play(hours, seed, cfg, play.play_scenes(cfg))
    _check_play_manifest(out, cfg)
    missing = {j.session: [k for k in range(j.num_episodes)
                           if not episode_exists(out, play_episode_name(seed, j.first_episode + k))]
               for j in jobs}
    todo = [j for j in jobs if missing[j.session]]
    names = [play_episode_name(seed, j.first_episode + k) for j in jobs
             for k in range(j.num_episodes)]
    skipped = sum(j.num_episodes for j in jobs if not missing[j.session])
    t0 = time.perf_counter()
    sessions = _SPREAD[0] if _SPREAD else run_pool
    results = sessions(play.run_session, [(j, cfg, seed, str(out)) for j in todo], workers,
                       total=sum(len(m) for m in missing.values()), desc="play")
    wall = time.perf_counter() - t0
    stats = [ep for r in results for ep in r]
    written = [s for s in stats if s["written"]]
    summary = {
        "episodes_total": len(names),
        "episodes_written": len(written),
        "episodes_skipped_existing": skipped + len(stats) - len(written),
        "robot_seconds_simulated": sum(s["robot_seconds"] for s in stats),
        "wall_seconds": wall,
        "contact_share": _mean([s["contact_share"] for s in stats]),
        "grasp_share": _mean([s["grasp_share"] for s in stats]),
        "objects_moved_per_episode": _mean([s["objects_moved"] for s in stats]),
    }
    return summary


PLAY_MANIFEST = "play_config.json"


def _check_play_manifest(out: Path, cfg: Any) -> None:
    """Refuse to add play made with another PlayConfig to a folder (episode names would
    mean different data); the first run writes the config it used."""
    current = json.loads(json.dumps(asdict(cfg)))
    path = out / PLAY_MANIFEST
    if path.is_file():
        stored = json.loads(path.read_text())
        diff = sorted(k for k in set(stored) | set(current) if stored.get(k) != current.get(k))
        if diff:
            raise ConfigError(
                f"{out} holds play made with other settings ({', '.join(diff)}: "
                f"{[stored.get(k) for k in diff]} there, {[current.get(k) for k in diff]} now);"
                " use another --out or the same settings"
            )
        return
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(current, indent=1))


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


# ---------------------------------------------------------------- expert
def expert_episode_name(task: str, scenario: str, seed: int, index: int, noise: float = 0.0,
                        visuals: str = "standard") -> str:
    """Deterministic name of expert attempt `index` (noise scale and visual pool are part
    of it: "train" scenes are named `<task>-train-...`)."""
    tag = f"-n{noise:g}" if noise else ""
    where = scenario if visuals == "standard" else visuals
    return f"{task}-{where}-s{seed}{tag}-{index:05d}"


_ENVS: dict[tuple, Any] = {}  # per process: envs by (task, scenario, variant, tablecloth)
MAX_CACHED_ENVS = 8  # each holds a GL context: the least recently used one is closed


def expert_episode(task: str, scenario: str | None = None, *, seed: int = 0,
                   steps: int | None = None, image_size: int = IMAGE_SIZE) -> Episode:
    """The scripted expert's rollout in the live sim, in memory: `steps` expert steps (default
    the task's whole horizon) with frames, segmentation, actions and states."""
    env = make_env(task, None if scenario in (None, "standard") else scenario, seed=seed,
                   image_size=image_size)
    try:
        n = env.max_steps if steps is None else int(steps)
        rec = record_episode(env, make_expert(env), env.reset(seed=seed), steps=n + 1,
                             dtype=np.float32)
        return Episode(**rec.arrays(), instruction=env.instruction, task=task, source="expert",
                       meta={"scenario": scenario or "standard"})
    finally:
        env.close()


def attempt_visuals(pool: str, seed: int, index: int) -> Visuals:
    """The visuals of expert attempt `index`: a draw of `pool` (standard: none)."""
    return sample_visuals(pool, np.random.default_rng(derive_seed(seed, index, 5)))


def _expert_env(task: str, scenario: str, index: int, ep_seed: int, visuals: Visuals):
    """The env for attempt `index`, reset to `ep_seed` (reused across attempts: no recompile;
    attempts with other visuals but the same tablecloth switch camera and lights in place)."""
    variant = index % len(SCENARIOS[scenario])
    key = (task, scenario, variant, visuals.tablecloth)
    if visuals.pool == "standard":
        pert = scenario_perturbation(scenario, index)
    else:
        pert = Perturbation(**visuals.perturbation_kwargs())
    if key not in _ENVS:
        if len(_ENVS) >= MAX_CACHED_ENVS:
            _ENVS.pop(next(iter(_ENVS))).close()
        _ENVS[key] = make_env(task, perturbation=pert, seed=ep_seed)
    env = _ENVS.pop(key)
    _ENVS[key] = env  # most recently used last
    if visuals.pool != "standard":
        env.set_perturbation(pert, seed=ep_seed)
    return env, env.reset(seed=ep_seed)


def run_expert_attempt(
    task: str, scenario: str, seed: int, index: int, noise: float, source: str,
    visuals: str = "standard",
) -> tuple[int, Episode, bool, bool]:
    """Roll out the scripted expert once; returns (index, episode, success, partial).

    Attempt `index` runs variant index of the scenario (variants cycle) with seed
    derive_seed(seed, index), under `attempt_visuals(visuals, seed, index)`; it ends when
    the env is done or the script is finished."""
    ep_seed = derive_seed(seed, index)
    drawn = attempt_visuals(visuals, seed, index)
    env, obs = _expert_env(task, scenario, index, ep_seed, drawn)
    expert = make_expert(env, noise=noise, seed=ep_seed)
    seen = {"partial": False, "tail": IDLE_TAIL_STEPS}  # after the script: record it holding still

    def step(_t: int, _action: np.ndarray, info) -> None:
        seen["partial"] = seen["partial"] or bool(info.partial)
        if getattr(expert, "finished", False):
            seen["tail"] -= 1

    rec = record_episode(env, expert, obs, steps=sys.maxsize, on_step=step, dtype=np.float32,
                         until=lambda info: info.done or seen["tail"] < 0)
    partial, success = seen["partial"], bool(rec.info.success)
    episode = Episode(
        **rec.arrays(),
        instruction="" if source == "other_task" else env.instruction, task=task, source=source,
        control_hz=float(env.cfg.control_hz), seed=ep_seed,
        meta={"scenario": scenario, "success": success, "partial": partial, "noise": noise,
              "attempt": index, "task_instruction": env.instruction},
    )
    if drawn.pool != "standard":
        episode.meta["visuals"] = drawn.meta()
    return index, episode, success, partial


def collect_expert(
    task: str, episodes: int, out: Path, workers: int, scenario: str = "standard", seed: int = 0,
    noise: float = 0.0, source: str = "expert", keep_failed: bool | None = None,
    max_attempts: int | None = None, visuals: str = "standard",
) -> dict[str, Any]:
    """Store the first `episodes` successful expert attempts (by index) under `out`.

    Attempt i always uses seed derive_seed(seed, i), so which attempts succeed,
    and therefore the dataset, does not depend on the number of workers or on
    interruptions. Failed attempts go to the ledger FAILED_LEDGER and are not retried.
    `keep_failed` (default: True for source other_task, False for expert) stores the
    failed attempts too, so the first `episodes` attempts are kept whatever their outcome.
    `visuals` is the pool each attempt's scene is drawn from (standard: the training scene)."""
    _check_expert_args(task, episodes, scenario, noise, source, [*TASKS, *SHARED_SCENE],
                       SCENARIOS)
    if visuals not in VISUAL_POOLS:
        raise ConfigError(f"visuals={visuals!r} must be one of {VISUAL_POOLS}")
    if visuals != "standard" and scenario != "standard":
        raise ConfigError(f"visuals={visuals!r} draws the scene itself: use scenario "
                          f"'standard', not {scenario!r}")
    if keep_failed is None:
        keep_failed = source == "other_task"
    out.mkdir(parents=True, exist_ok=True)
    ledger_path = out / FAILED_LEDGER
    key = expert_episode_name(task, scenario, seed, 0, noise, visuals).rsplit("-", 1)[0]
    ledger = json.loads(ledger_path.read_text()) if ledger_path.is_file() else {}
    max_attempts = max_attempts or 3 * episodes + 10
    names = [expert_episode_name(task, scenario, seed, i, noise, visuals)
             for i in range(max_attempts)]
    have = [i for i, n in enumerate(names) if episode_exists(out, n)]
    kept = sum(1 for i in have if keep_failed or _stored_success(out, names[i]))
    done = set(have) | set(ledger.get(key, []))
    todo = [i for i in range(max_attempts) if i not in done]
    s = {"written": 0, "failed": 0, "attempted": 0, "existing": len(have),
         "failed_earlier": len(done) - len(have), "target": episodes}
    with tqdm(total=episodes, initial=min(kept, episodes), desc=f"expert {task}", unit="ep") as bar:
        while kept < episodes and todo:
            batch, todo = todo[: 2 * max(1, workers)], todo[2 * max(1, workers):]
            jobs = [(task, scenario, seed, i, noise, source, visuals) for i in batch]
            attempts = _SPREAD[1] if _SPREAD else run_attempts
            for index, episode, success, _ in sorted(attempts(jobs, workers), key=lambda r: r[0]):
                if kept >= episodes:
                    break  # later attempts of the batch are dropped, not recorded
                s["attempted"] += 1
                if not success:
                    s["failed"] += 1
                    ledger.setdefault(key, []).append(index)
                if success or keep_failed:
                    write_episode(out, episode, names[index])
                    kept, s["written"] = kept + 1, s["written"] + 1
                    bar.update(1)
            ledger_path.write_text(json.dumps(ledger, indent=1))
    s["kept"] = kept
    return s


def _stored_success(out: Path, name: str) -> bool:
    return bool(read_meta(out / EPISODES_DIR / name).get("meta", {}).get("success", True))


_POOLS: dict[int, cf.ProcessPoolExecutor] = {}


def run_attempts(jobs: list[tuple], workers: int) -> list[tuple]:
    """Expert attempts of one batch, over a process pool kept for the whole collection."""
    if workers <= 1:
        return [run_expert_attempt(*job) for job in jobs]
    if workers not in _POOLS:
        _POOLS[workers] = start_pool(workers)
    return list(_POOLS[workers].map(_expert_job, jobs))


def _expert_job(job: tuple) -> tuple:
    return run_expert_attempt(*job)


def _shutdown_pools() -> None:
    """Stop the worker pools and free this process's cached environments."""
    for pool in _POOLS.values():
        pool.shutdown()
    _POOLS.clear()
    for env in _ENVS.values():
        env.close()
    _ENVS.clear()


def _check_expert_args(task, episodes, scenario, noise, source, tasks, scenarios) -> None:
    if task not in tasks:
        raise ConfigError(f"unknown task {task!r}; known tasks: {sorted(tasks)}")
    if scenario not in scenarios:
        raise ConfigError(f"unknown scenario {scenario!r}; known: {sorted(scenarios)}")
    if episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {episodes}")
    if not (math.isfinite(noise) and noise >= 0):
        raise ConfigError(f"--noise must be a number >= 0, got {noise}")
    if source not in ("expert", "other_task"):
        raise ConfigError(f"--source must be expert or other_task, got {source!r}")
