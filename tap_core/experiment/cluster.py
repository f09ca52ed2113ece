"""`tap experiment --ray ADDRESS`: the experiment's phases as Ray tasks on a cluster.

Collection sessions and expert attempts, every training run (one task reserving
`--train-cpus` CPUs, and a GPU when the cluster has one) and every evaluation trial run as
Ray tasks; the driver keeps the phases' order (Stage 2 after its Stage 1, test after val) and
is the only writer of the results store (PostgreSQL: every node's rows in one server; each
row once, by its uid). Files go to the experiment folder inside `--shared-dir`, a folder
every node mounts; without one they travel through Ray's object store (shipping.py): each
task's inputs put there by the driver, its outputs returned to it, a training run's resume
state sent home as it is saved (FileSink). A task lost with its node runs again on another
(`RETRIES`): a training run resumes from its last resume state in the experiment folder, a
trial's row is stored once whichever attempt finishes it. A training task records the
device it chose on its node (attempts.jsonl)."""

from __future__ import annotations

import contextlib
import functools
import json
import os
import shutil
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pandas as pd
import sqlalchemy as sa
import torch
from tqdm import tqdm

from tap_core import checkpoint
from tap_core.data import collect, play
from tap_core.errors import ConfigError
from tap_core.evaluation.protocol import EXPERT, EvalConfig, Job
from tap_core.evaluation.rollout import init_worker, run_job
from tap_core.evaluation.runner import evaluate, ray_results
from tap_core.experiment import shipping
from tap_core.resume import resumed_step
from tap_core.train import TrainConfig, train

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


def _shipped_session(fn, *job) -> tuple[Any, bytes]:
    """One collection session on a node that does not share the driver's folder: the
    episodes written into a folder of this node (the job's last argument is where they go)
    and returned as tar bytes beside the session's result."""
    node = shipping.node_dir(ray_module().get_runtime_context().get_node_id())
    work = node / "collect" / uuid.uuid4().hex[:12]
    try:
        result = fn(*job[:-1], str(work), play.NullProgress())
        return result, shipping.pack(work, f"the episodes of play session {getattr(job[0], 'session', '?')}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _ray_pool(fn, jobs, workers: int, total: int, desc: str, on_result=None,
              ship: bool = False) -> list[Any]:
    """collect.run_pool over Ray: one task per session; the bar counts finished sessions'
    episodes. With `ship` each session's episodes come back as bytes and are unpacked into
    the folder it was given (its last argument), the episodes already there kept."""
    ray = ray_module()
    remote = ray.remote(num_cpus=1, max_retries=RETRIES)(_shipped_session if ship else _session)
    pending = {remote.remote(fn, *job): job for job in jobs}
    results: list[Any] = []
    with tqdm(total=total, desc=desc, unit="ep", dynamic_ncols=True) as bar:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            job = pending.pop(ready[0])
            result = ray.get(ready[0])
            if ship:
                result, episodes = result
                shipping.unpack(episodes, job[-1],
                                keep=lambda name, out=job[-1]: not _episode_there(out, name))
            results.append(result)
            bar.update(len(result) if isinstance(result, list) else 1)
    return results


def _episode_there(out: str, member: str) -> bool:
    """Whether the episode a shipped file belongs to is complete in `out` already."""
    parts = Path(member).parts
    return len(parts) > 2 and (Path(out) / parts[0] / parts[1] / "meta.json").is_file()


def _ray_batch(jobs: list[tuple], workers: int) -> list[tuple]:
    """collect.run_attempts over Ray: one task per expert attempt; the driver writes the kept
    episodes and the failure ledger, as it does locally."""
    ray = ray_module()
    remote = ray.remote(num_cpus=1, max_retries=RETRIES)(collect.run_expert_attempt)
    return ray.get([remote.remote(*job) for job in jobs])


def collection_on_ray(ship: bool = False) -> contextlib.AbstractContextManager[None]:
    """While the data phases run: collect_play's sessions and collect_expert's attempts are
    Ray tasks (collect.spread_over); with `ship` the sessions' episodes come back as bytes
    (the expert attempts return theirs anyway)."""
    return collect.spread_over(functools.partial(_ray_pool, ship=ship), _ray_batch)


# ----------------------------------------------------------------------------- training
def device_choice() -> dict[str, Any]:
    """The device this node trains on (train.py's rule: CUDA when torch sees a device, else
    the CPU) and the GPUs Ray gave the task (ray.get_gpu_ids(): a node declared with GPUs that
    has no CUDA device trains on its CPU, and says so)."""
    gpus = [str(g) for g in ray_module().get_gpu_ids()]
    cuda = torch.cuda.is_available()
    return {"device": "cuda" if cuda else "cpu", "ray_gpus": gpus,
            "cuda_device": torch.cuda.get_device_name(0) if cuda else None}


def _attempt(out: Path, **extra) -> dict[str, Any]:
    """Append this attempt's line to attempts.jsonl: its node, the step of the resume state it
    found, the latest step checkpoint it found, its device; returns it."""
    saved = [int(p.stem.split("-")[1]) for p in out.glob("step-*.safetensors")
             if p.with_suffix(".json").is_file()]
    line = {"node": ray_module().get_runtime_context().get_node_id(), "pid": os.getpid(),
            "started": time.time(), "resumed_from": resumed_step(out),
            "last_saved": max(saved, default=0), **device_choice(), **extra}
    with open(out / ATTEMPTS_FILE, "a") as f:
        f.write(json.dumps(line) + "\n")
    return line


def train_task(cfg: TrainConfig, shipped: dict | None = None) -> dict[str, Any]:
    """One training run inside a Ray worker: resumed from the resume state in its folder when
    an earlier attempt (a lost node's, a killed driver's) left one. Each attempt appends its
    node, the step it resumed from, the last checkpoint step it found and its device to
    attempts.jsonl. With `shipped` (no shared folder) the run's inputs come through the
    object store and its folder lives on this node (`_train_shipped`)."""
    if shipped is not None:
        return _train_shipped(cfg, shipped)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    line = _attempt(out)
    t0 = time.time()
    train(replace(cfg, resume=(out / "resume.json").is_file()), progress=False)
    return {"seconds": round(time.time() - t0, 1), "resumed_from": line["resumed_from"],
            "device": line["device"], "node": line["node"]}


RUN_STATE = ("resume.json", "resume.safetensors", "metrics.jsonl", ATTEMPTS_FILE)
PUSH_EVERY_S = 1.0  # how often a shipped training task sends its new resume state home


class FileSink:
    """A Ray actor on the driver's node (no CPU): the experiment folder's door for tasks on
    nodes that do not share it. `fetch` packs a training run's folder (what a retried task
    resumes from), `put` unpacks a task's files into one (its resume state as it is saved,
    its checkpoints at the end), both inside the experiment folder."""

    def __init__(self, root: str) -> None:
        self.root = Path(root).resolve()

    def _folder(self, rel: str) -> Path:
        folder = (self.root / rel).resolve()
        if self.root not in folder.parents:
            raise ConfigError(f"{rel!r} is not a folder inside {self.root}")
        return folder

    def fetch(self, rel: str) -> bytes:
        return shipping.pack(self._folder(rel), f"the training run {rel}")

    def put(self, rel: str, data: bytes) -> list[str]:
        return shipping.unpack(data, self._folder(rel))


def _state_snapshot(out: Path, rewrite: dict[str, str]) -> tuple[int, bytes] | None:
    """The resume state of `out` with its metrics, attempts and the step checkpoints up to
    its step, packed whole: None while train.py is between the two renames of a save, before
    the checkpoint of the state's step is complete (its sidecar is there: checkpoint.save
    renames the weights first), or when it saved again while packing. So the home copy's
    latest step checkpoint is always its resume state's step, as train.py keeps it."""
    if (out / ".resume.json.tmp").exists() or not (out / "resume.json").is_file():
        return None
    step, inode = resumed_step(out), (out / "resume.safetensors").stat().st_ino
    if not (out / f"step-{step:08d}.json").is_file():
        return None
    steps = [int(p.stem.split("-")[1]) for p in out.glob("step-*.json")]
    names = [*RUN_STATE, *(f"step-{s:08d}{x}" for s in steps if s <= step
                           for x in (".safetensors", ".json"))]
    data = shipping.pack(out, f"the resume state of {out.name}", names, rewrite)
    unchanged = (not (out / ".resume.json.tmp").exists() and resumed_step(out) == step
                 and (out / "resume.safetensors").stat().st_ino == inode)
    return (step, data) if unchanged else None


def _train_shipped(cfg: TrainConfig, shipped: dict) -> dict[str, Any]:
    """A training run on a node that does not share the driver's folder: its datasets and
    init_from checkpoint unpacked from the object store into this node's cache, its folder
    (with the resume state an earlier attempt sent home) fetched from the driver's FileSink
    into a folder of its own; while it trains a thread sends each new resume state home, so
    a retry on another node resumes from it; at the end its whole folder goes back (the JSON
    files naming the driver's paths, not this node's)."""
    ray = ray_module()
    node = shipping.node_dir(ray.get_runtime_context().get_node_id())
    work = node / "train" / uuid.uuid4().hex[:12]
    out = work / Path(cfg.out).name
    data = [str(shipping.cached(node, key, lambda r=ref: ray.get(r)))
            for key, ref in shipped["data"]]
    init = None
    if shipped.get("init") is not None:
        key, ref = shipped["init"]
        init = str(shipping.cached(node, key, lambda: ray.get(ref))
                   / Path(cfg.init_from).name)
    sink, rel = shipped["sink"], shipped["rel"]
    shipping.unpack(ray.get(sink.fetch.remote(rel)), out)
    rewrite = {str(out): cfg.out, **dict(zip(data, cfg.data, strict=True))}
    if init is not None:
        rewrite[str(Path(init).parent)] = str(Path(cfg.init_from).parent)
    line = _attempt(out, shipped=True, scratch=str(work))
    ray.get(sink.put.remote(rel, shipping.pack(out, "attempts", [ATTEMPTS_FILE], rewrite)))
    stop = threading.Event()

    def push() -> None:
        sent = line["resumed_from"]
        while not stop.wait(PUSH_EVERY_S):
            snap = _state_snapshot(out, rewrite)
            if snap is not None and snap[0] > sent:
                ray.get(sink.put.remote(rel, snap[1]))
                sent = snap[0]

    pusher = threading.Thread(target=push, name="tap-resume-push", daemon=True)
    pusher.start()
    t0 = time.time()
    try:
        local = replace(cfg, data=data, out=str(out), resume=(out / "resume.json").is_file(),
                        **({"init_from": init} if init is not None else {}))
        train(local, progress=False)
    finally:
        stop.set()
        pusher.join()
    folder = shipping.pack(out, f"the training run {rel}", rewrite=rewrite)
    shutil.rmtree(work, ignore_errors=True)
    return {"seconds": round(time.time() - t0, 1), "resumed_from": line["resumed_from"],
            "device": line["device"], "node": line["node"], "folder": folder}


def read_attempts(out: str | Path) -> list[dict[str, Any]]:
    """The attempts a training run's tasks recorded (attempts.jsonl), oldest first."""
    path = Path(out) / ATTEMPTS_FILE
    return [json.loads(s) for s in path.read_text().splitlines() if s] if path.is_file() else []


def _driver_sink(root: Path) -> Any:
    """A FileSink actor for `root`, pinned to this driver's node."""
    ray = ray_module()  # its import brings ray.util.scheduling_strategies
    here = ray.get_runtime_context().get_node_id()
    pinned = ray.util.scheduling_strategies.NodeAffinitySchedulingStrategy(here, soft=False)
    return ray.remote(num_cpus=0)(FileSink).options(scheduling_strategy=pinned).remote(str(root))


class Shipper:
    """The driver's side of shipping: each folder (a dataset, a checkpoint's pair of files)
    put in the object store once, as (content key, ObjectRef)."""

    def __init__(self) -> None:
        self.refs: dict[tuple[str, str], tuple[str, Any]] = {}

    def folder(self, path: str | Path, names: list[str] | None = None) -> tuple[str, Any]:
        key = shipping.content_key(path, names)
        if (str(path), key) not in self.refs:
            data = shipping.pack(path, f"{path}", names)
            self.refs[(str(path), key)] = (key, ray_module().put(data))
        return self.refs[(str(path), key)]

    def checkpoint(self, path: str) -> tuple[str, Any]:
        """A checkpoint's weights and sidecar, as a folder of those two files."""
        weights, sidecar = checkpoint.paths(path)
        return self.folder(weights.parent, [weights.name, sidecar.name])


def _shipped_inputs(cfg: TrainConfig, ship: Shipper, sink: Any, root: Path) -> dict:
    """What `_train_shipped` needs of `cfg`: its datasets' and init_from's refs, the sink."""
    rel = Path(cfg.out).resolve().relative_to(root.resolve()).as_posix()
    return {"data": [ship.folder(d) for d in cfg.data], "sink": sink, "rel": rel,
            "init": ship.checkpoint(cfg.init_from) if cfg.init_from else None}


def train_on_cluster(plans: dict[str, TrainConfig], cpus: float,
                     ship_root: Path | None = None) -> dict[str, float]:
    """Every plan as one Ray task at once (each `cpus` CPUs, and one GPU when the cluster has
    any: the task then runs on a node with one and trains on its CUDA device where torch
    sees one); returns each run's seconds as its task finishes. With `ship_root` (the
    experiment folder, on no shared folder) the tasks' files travel through the object store
    and each run's folder is unpacked into its place there as its task finishes."""
    ray = ray_module()
    gpus = 1 if ray.cluster_resources().get("GPU", 0) >= 1 else 0
    remote = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=RETRIES)(train_task)
    ship, sink = (Shipper(), _driver_sink(ship_root)) if ship_root is not None else (None, None)
    refs = {remote.remote(cfg, None if ship is None else
                          _shipped_inputs(cfg, ship, sink, ship_root)): name
            for name, cfg in plans.items()}
    seconds: dict[str, float] = {}
    pending = list(refs)
    with tqdm(total=len(refs), desc="train (ray)", unit="run", dynamic_ncols=True) as bar:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            name = refs[ready[0]]
            result = ray.get(ready[0])
            if "folder" in result:
                shipping.unpack(result["folder"], plans[name].out)
            seconds[name] = result["seconds"]
            bar.update()
    return seconds


# ----------------------------------------------------------------------------- evaluation
def _shipped_trial(job: Job, ckpt: tuple[str, Any] | None, folder: str,
                   keep_videos: str) -> tuple[dict[str, Any], dict[str, bytes]]:
    """One trial on a node that does not share the driver's folder: the checkpoint from this
    node's cache (unpacked from the object store the first time), the trace and video written
    in a folder of its own and returned as bytes beside the row (paths relative to the
    store's folder, as on the driver), the row naming the driver's checkpoint path."""
    ray = ray_module()
    init_worker()
    node = shipping.node_dir(ray.get_runtime_context().get_node_id())
    local = job
    if ckpt is not None:
        key, ref = ckpt
        path = shipping.cached(node, key, lambda: ray.get(ref)) / Path(job.checkpoint).name
        local = replace(job, checkpoint=str(path))
    work = node / "eval" / uuid.uuid4().hex[:12]
    try:
        row = run_job(local, str(work / folder), keep_videos)
        files = shipping.read_files(work / folder, f"the trial {job.uid}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {**row, "checkpoint": job.checkpoint}, files


def evaluate_shipped(cfg: EvalConfig) -> pd.DataFrame:
    """`evaluate(cfg)` with one Ray task per trial on a cluster without a shared folder:
    each checkpoint put in the object store once, each trial's trace and video written on the
    driver (beside its store's eval folder) as its row is stored."""
    ray = ray_module()
    remote = ray.remote(num_cpus=1, max_retries=RETRIES)(_shipped_trial)
    ship = Shipper()

    def execute(todo, out_dir, cfg, should_stop):
        root = Path(out_dir).parent
        refs = {j.checkpoint: ship.checkpoint(j.checkpoint) for j in todo
                if j.checkpoint != EXPERT}
        pending = [remote.remote(j, refs.get(j.checkpoint), Path(out_dir).name,
                                 cfg.keep_videos) for j in todo]
        for row, files in ray_results(ray, pending, should_stop):
            shipping.write_files(files, root)
            yield row

    return evaluate(cfg, execute=execute)


# ----------------------------------------------------------------------------- the run
def ships(ray: str | None, shared_dir: str | None) -> bool:
    """Whether an experiment's files travel through the object store: on a cluster (not
    `--ray local`, this machine alone) given no --shared-dir."""
    return ray is not None and ray != "local" and shared_dir is None


@contextlib.contextmanager
def session(address: str | None, ship: bool = False) -> Iterator[None]:
    """While an experiment runs: with an address, joined to that cluster and its collection
    as Ray tasks (the training and evaluation phases ask for their tasks themselves; `ship`:
    its files through the object store); without one, nothing changes."""
    if address is None:
        yield
        return
    where = "files through the object store" if ship else "files in the shared folder"
    print(f"[experiment] on the Ray cluster at {address}: {describe(resources(address))}; "
          f"{where}", flush=True)
    with collection_on_ray(ship):
        yield
