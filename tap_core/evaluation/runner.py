"""Running an evaluation's missing trials: locally in worker processes or as Ray tasks.

Finished trials are stored as they complete, so a cancelled or killed run resumes.
`SweepTask` drives a run from a background thread for the app (progress, cancel).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from concurrent.futures import as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import pandas as pd
from tqdm import tqdm

from tap_core.errors import ConfigError, TapError
from tap_core.evaluation.protocol import EvalConfig, Job, plan_jobs, refuse_test_selected
from tap_core.evaluation.rollout import init_worker, run_job
from tap_core.parallel import process_pool
from tap_core.sim.render import release_gl
from tap_core.store import LabelStore
from tap_core.workspace import default_db_url, workspace_dir


# ----------------------------------------------------------------------------- running
def evaluate(cfg: EvalConfig, progress: bool = True,
             on_progress: Callable[[int, int], None] | None = None,
             should_stop: Callable[[], bool] | None = None,
             execute: Callable[..., Iterable[dict[str, Any]]] | None = None) -> pd.DataFrame:
    """Run every episode not yet in the store; returns all rows of this protocol.

    `on_progress(done, total)` and `should_stop()` let a page show progress and
    cancel; finished episodes are stored as they complete, so a cancelled or
    interrupted run resumes where it stopped. `execute(todo, out_dir, cfg, should_stop)`
    runs the missing jobs and yields their rows (default: `cfg.workers` local processes).
    Each row records `cfg.split` (None: unsplit); a `test` run refuses a checkpoint selected
    on test (protocol.refuse_test_selected)."""
    refuse_test_selected(cfg)
    store = LabelStore(cfg.store_url or default_db_url())
    jobs = plan_jobs(cfg)
    # models with byte-identical weights share a uid (it names what is measured): run it once
    todo = list({j.uid: j for j in jobs if store.episode_by_uid(j.uid) is None}.values())
    if progress:
        print(f"[evaluate] {len(jobs)} episodes, {len(jobs) - len(todo)} already in the store, "
              f"{len(todo)} to run with {cfg.workers} workers")
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), disable=not progress,
               desc="evaluate", dynamic_ncols=True)
    done = len(jobs) - len(todo)
    for row in (execute or _execute)(todo, video_root(cfg), cfg, should_stop):
        store.add_episode(**{**row, "split": cfg.split}, if_new=True)  # another run's: kept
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
    """Where the videos and traces of `cfg` go (eval_folder)."""
    return str(eval_folder(cfg.store_url, cfg.video_dir))


def eval_folder(store_url: str | None, video_dir: str | Path | None = None) -> Path:
    """Where an evaluation's videos and traces go: `video_dir`, else the `eval` folder beside
    a SQLite store, else the workspace's. A store's rows name them relative to its parent."""
    if video_dir:
        return Path(video_dir)
    if store_url and store_url.startswith("sqlite:///"):
        return Path(store_url[len("sqlite:///"):]).resolve().parent / "eval"
    return workspace_dir() / "eval"


def rows_of(store, jobs: Iterable[Job]) -> pd.DataFrame:
    """The stored rows of these jobs, each under its job's model name (a row stored earlier
    under another name, or shared by two models of identical weights, is each job's)."""
    results = store.results()
    if not len(results):
        return results
    names = {}
    for job in jobs:
        names.setdefault(job.uid, []).append(job.model)
    mine = results[results["uid"].isin(names)]
    return mine.assign(model=mine["uid"].map(names)).explode("model").reset_index(drop=True)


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
    with process_pool(cfg.workers, initializer=init_worker) as pool:
        futures = [pool.submit(run_job, j, out_dir, cfg.keep_videos) for j in jobs]
        for future in as_completed(futures):
            if should_stop and should_stop():
                for f in futures:
                    f.cancel()
                return
            yield future.result()


# ----------------------------------------------------------------------------- executors
class Executor(Protocol):
    """Runs an evaluation's missing trials and stores them; returns every row of `cfg`."""

    def evaluate(self, cfg: EvalConfig, progress: bool,
                 on_progress: Callable[[int, int], None] | None,
                 should_stop: Callable[[], bool] | None) -> pd.DataFrame: ...


class LocalExecutor:
    """Trials in local worker processes (`cfg.workers`): evaluate's own process pool (with one
    worker, evaluate runs them in this thread)."""

    def evaluate(self, cfg: EvalConfig, progress: bool = True,
                 on_progress: Callable[[int, int], None] | None = None,
                 should_stop: Callable[[], bool] | None = None) -> pd.DataFrame:
        """evaluate(cfg): the missing trials in `cfg.workers` processes."""
        try:
            return evaluate(cfg, progress=progress, on_progress=on_progress,
                               should_stop=should_stop)
        finally:
            release_gl()  # in-process trials leave a cached env's context current here


def _ray_trial(job: Job, out_dir: str, keep_videos: str) -> dict[str, Any]:
    """One trial inside a Ray worker (agents and envs stay cached per worker process)."""
    init_worker()
    return run_job(job, out_dir, keep_videos)


@dataclass
class RayExecutor:
    """One Ray task per trial on the cluster at `address` ("local" starts one here, "auto"
    joins a running one). Videos and traces are written where the worker runs: on a real
    cluster, point `video_dir` at a shared filesystem."""

    address: str = "local"  # ray.init address
    num_cpus: float = 1.0  # CPUs reserved per trial

    def evaluate(self, cfg: EvalConfig, progress: bool = True,
                 on_progress: Callable[[int, int], None] | None = None,
                 should_stop: Callable[[], bool] | None = None) -> pd.DataFrame:
        """The missing trials as Ray tasks; each row is stored as its task finishes."""
        try:
            import ray  # heavy: ray
        except ImportError:
            raise ConfigError("Ray is not installed: pip install 'tap-workbench[ray]' (or "
                              "drop --ray to use local processes)") from None

        ray.init(address=self.address, ignore_reinit_error=True, log_to_driver=False)
        remote = ray.remote(num_cpus=self.num_cpus)(_ray_trial)

        def execute(todo, out_dir, cfg, should_stop):
            pending = [remote.remote(j, out_dir, cfg.keep_videos) for j in todo]
            yield from ray_results(ray, pending, should_stop)

        return evaluate(cfg, progress=progress, on_progress=on_progress,
                           should_stop=should_stop, execute=execute)


def ray_results(ray, pending: list, should_stop: Callable[[], bool] | None):
    """Each Ray task's result as it finishes; every task still pending is cancelled once
    `should_stop()` says so."""
    while pending:
        if should_stop and should_stop():
            for ref in pending:
                ray.cancel(ref)
            return
        ready, pending = ray.wait(pending, num_returns=1, timeout=0.5)
        yield from (ray.get(ref) for ref in ready)


def run_sweep(cfg: EvalConfig, executor: Executor | None = None, progress: bool = True,
              on_progress: Callable[[int, int], None] | None = None,
              should_stop: Callable[[], bool] | None = None) -> pd.DataFrame:
    """Run the sweep's (or protocol's) missing trials with `executor` (default: local
    processes); returns every stored row of the config."""
    return (executor or LocalExecutor()).evaluate(cfg, progress, on_progress, should_stop)


def evaluate_with_ray(cfg: EvalConfig, address: str, progress: bool = True) -> pd.DataFrame:
    """`tap evaluate --ray ADDRESS`: the same evaluation as Ray tasks per trial."""
    return run_sweep(cfg, RayExecutor(address), progress=progress)


def stored_rows(cfg: EvalConfig) -> pd.DataFrame:
    """The rows of `cfg` already in its results store (nothing is run)."""
    store = LabelStore(cfg.store_url or default_db_url())
    try:
        return rows_of(store, plan_jobs(cfg))
    finally:
        store.close()


class SweepTask:
    """A sweep running in a background thread: progress, cancel, result or error message.

    The thread only drives the executor (whose trials run in worker processes); the page
    polls `done` / `total` and calls `cancel()`, which stops after the trials in flight (with
    several local workers evaluate hands each one batches of 5 trials, so progress and
    cancellation move in batches)."""

    def __init__(self, cfg: EvalConfig, executor: Executor | None = None) -> None:
        self.cfg, self.executor = cfg, executor
        self.total = len(plan_jobs(cfg))
        self.done = 0
        self.result: pd.DataFrame | None = None
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="tap-sweep")

    def start(self) -> SweepTask:
        """Start the background thread; returns self."""
        self._thread.start()
        return self

    def _progress(self, done: int, total: int) -> None:
        self.done, self.total = done, total

    def _run(self) -> None:
        try:
            self.done = len(stored_rows(self.cfg))  # a resumed sweep starts where it stopped
            self.result = run_sweep(self.cfg, self.executor, progress=False,
                                    on_progress=self._progress, should_stop=self._stop.is_set)
            self.done = len(self.result)
        except TapError as err:
            self.error = str(err)
        except Exception as err:  # a worker crash: report it, keep what was stored
            self.error = f"the sweep stopped: {type(err).__name__}: {err}"

    def cancel(self) -> None:
        """Ask the sweep to stop once the trials in flight are stored."""
        self._stop.set()

    @property
    def cancelled(self) -> bool:
        """Whether cancel() was called."""
        return self._stop.is_set()

    @property
    def running(self) -> bool:
        """Whether the background thread is still working."""
        return self._thread.is_alive()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the sweep ends (True) or the timeout passes (False)."""
        self._thread.join(timeout)
        return not self._thread.is_alive()


