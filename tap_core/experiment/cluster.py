"""`tap experiment --ray ADDRESS`: the experiment's phases as Ray tasks on a cluster.

Collection sessions and expert attempts, every training run (one task reserving
`--train-cpus` CPUs, and a GPU when the cluster has one) and every evaluation trial run as
Ray tasks; the driver keeps the phases' order (Stage 2 after its Stage 1, test after val) and
is the only writer of the results store (PostgreSQL: every node's rows in one server; each
row once, by its uid). Files go to the experiment folder inside `--shared-dir`, a folder
every node mounts (shipping them through Ray's object store instead is not built). A task
lost with its node runs again on another (`RETRIES`): a training run resumes from its
last resume state in the shared folder, a trial's row is stored once whichever attempt
finishes it."""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from tqdm import tqdm

from tap_core.data import collect, play
from tap_core.errors import ConfigError
from tap_core.train import TrainConfig, resumed_step, train

RETRIES = 3  # Ray's max_retries: a task lost with its node (or worker) runs again elsewhere
ATTEMPTS_FILE = "attempts.jsonl"  # in a training run's folder: one line per task attempt


def ray_module():
    """The `ray` package, or a ConfigError saying how to install it."""
    try:
        import ray  # heavy: ray
    except ImportError:
        raise ConfigError("Ray is not installed: pip install 'tap-workbench[ray]' (or drop "
                          "--ray to run the experiment in local processes)") from None
    return ray


def connect(address: str) -> Any:
    """Join (or, for "local", start) the Ray cluster at `address`; returns the ray module."""
    ray = ray_module()
    if not ray.is_initialized():
        try:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        except ConnectionError as err:
            raise ConfigError(f"--ray {address}: no Ray cluster answers there ({err}); start "
                              "one with `ray start --head`") from err
    return ray


def resources(address: str) -> dict[str, float]:
    """The cluster's CPUs, GPUs and live nodes, as Ray sees them now."""
    ray = connect(address)
    total = ray.cluster_resources()
    nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
    return {"CPU": float(total.get("CPU", 0)), "GPU": float(total.get("GPU", 0)),
            "nodes": float(nodes)}


def describe(res: dict[str, float]) -> str:
    """A cluster's size in words: 3 nodes, 3 CPUs, 0 GPUs."""
    return f"{res['nodes']:g} nodes, {res['CPU']:g} CPUs, {res['GPU']:g} GPUs"


# ----------------------------------------------------------------------------- the store
def ensure_database(url: str) -> None:
    """Create the PostgreSQL database of `url` when the server has none of that name (from
    the server's `postgres` database; the user needs CREATEDB)."""
    target = sa.make_url(url)
    if target.get_backend_name() != "postgresql":
        return
    admin = sa.create_engine(target.set(database="postgres"), isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as conn:
            found = conn.execute(sa.text("SELECT 1 FROM pg_database WHERE datname = :n"),
                                 {"n": target.database}).first()
            if found is None:
                conn.exec_driver_sql(f'CREATE DATABASE "{target.database}"')
    except sa.exc.ProgrammingError as err:
        if "already exists" not in str(err):  # another driver created it meanwhile
            raise ConfigError(f"cannot create the results database {target.database!r}: "
                              f"{str(err.orig or err).splitlines()[0]} (create it, or give "
                              "the user CREATEDB)") from err
    except sa.exc.OperationalError as err:
        raise ConfigError(f"cannot reach the results store "
                          f"{target.render_as_string(hide_password=True)}: "
                          f"{str(err.orig or err).splitlines()[0]}") from err
    finally:
        admin.dispose()


# ----------------------------------------------------------------------------- collection
def _session(fn, *job) -> Any:
    """One collection session inside a Ray worker (no progress queue: the driver counts)."""
    return fn(*job, play.NullProgress())


def _ray_pool(fn, jobs, workers: int, total: int, desc: str, on_result=None) -> list[Any]:
    """collect.run_pool over Ray: one task per session; the bar counts finished sessions'
    episodes."""
    ray = ray_module()
    remote = ray.remote(num_cpus=1, max_retries=RETRIES)(_session)
    pending = [remote.remote(fn, *job) for job in jobs]
    results: list[Any] = []
    with tqdm(total=total, desc=desc, unit="ep", dynamic_ncols=True) as bar:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            result = ray.get(ready[0])
            results.append(result)
            bar.update(len(result) if isinstance(result, list) else 1)
    return results


def _ray_batch(jobs: list[tuple], workers: int) -> list[tuple]:
    """collect.run_attempts over Ray: one task per expert attempt; the driver writes the kept
    episodes and the failure ledger, as it does locally."""
    ray = ray_module()
    remote = ray.remote(num_cpus=1, max_retries=RETRIES)(collect.run_expert_attempt)
    return ray.get([remote.remote(*job) for job in jobs])


def collection_on_ray() -> contextlib.AbstractContextManager[None]:
    """While the data phases run: collect_play's sessions and collect_expert's attempts are
    Ray tasks (collect.spread_over)."""
    return collect.spread_over(_ray_pool, _ray_batch)


# ----------------------------------------------------------------------------- training
def train_task(cfg: TrainConfig) -> dict[str, Any]:
    """One training run inside a Ray worker: resumed from the resume state in its folder when
    an earlier attempt (a lost node's, a killed driver's) left one. Each attempt appends its
    node, the step it resumed from and the last checkpoint step it found to attempts.jsonl."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    start = resumed_step(out)
    saved = [int(p.stem.split("-")[1]) for p in out.glob("step-*.safetensors")]
    node = ray_module().get_runtime_context().get_node_id()
    line = {"node": node, "pid": os.getpid(), "started": time.time(), "resumed_from": start,
            "last_saved": max(saved, default=0)}
    with open(out / ATTEMPTS_FILE, "a") as f:
        f.write(json.dumps(line) + "\n")
    t0 = time.time()
    train(replace(cfg, resume=(out / "resume.json").is_file()), progress=False)
    return {"seconds": round(time.time() - t0, 1), "resumed_from": start}


def read_attempts(out: str | Path) -> list[dict[str, Any]]:
    """The attempts a training run's tasks recorded (attempts.jsonl), oldest first."""
    path = Path(out) / ATTEMPTS_FILE
    return [json.loads(s) for s in path.read_text().splitlines() if s] if path.is_file() else []


def train_on_cluster(plans: dict[str, TrainConfig], cpus: float) -> dict[str, float]:
    """Every plan as one Ray task at once (each `cpus` CPUs, and one GPU when the cluster has
    any: the node's device is then CUDA); returns each run's seconds as its task finishes."""
    ray = ray_module()
    gpus = 1 if ray.cluster_resources().get("GPU", 0) >= 1 else 0
    remote = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=RETRIES)(train_task)
    refs = {remote.remote(cfg): name for name, cfg in plans.items()}
    seconds: dict[str, float] = {}
    pending = list(refs)
    with tqdm(total=len(refs), desc="train (ray)", unit="run", dynamic_ncols=True) as bar:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            seconds[refs[ready[0]]] = ray.get(ready[0])["seconds"]
            bar.update()
    return seconds


# ----------------------------------------------------------------------------- the run
@contextlib.contextmanager
def session(address: str | None) -> Iterator[None]:
    """While an experiment runs: with an address, joined to that cluster and its collection
    as Ray tasks (the training and evaluation phases ask for their tasks themselves); without
    one, nothing changes."""
    if address is None:
        yield
        return
    print(f"[experiment] on the Ray cluster at {address}: {describe(resources(address))}",
          flush=True)
    with collection_on_ray():
        yield
