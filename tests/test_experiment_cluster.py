"""`tap experiment --ray`: the experiment on a real multi-node Ray cluster
(ray.cluster_utils.Cluster: a head without CPUs and two worker nodes of one CPU each, their
raylets on this machine, sharing its filesystem as the --shared-dir) with its rows in
PostgreSQL. One run of the cluster_smoke scale (smoke with one scenario, one candidate
checkpoint and a Stage 1 long enough to be killed in) serves both cluster tests, to stay inside
the suite's time: during it the node training Stage 1 is killed after its first checkpoint, and
a node running val trials is killed during the selection (each replaced by a fresh node). One
test checks it leaves what the local pipeline leaves, the other what the faults left."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import threading
import time
from dataclasses import replace
from pathlib import Path

import pandas as pd
import pytest

from tap_core import checkpoint
from tap_core.cli import main
from tap_core.errors import ConfigError
from tap_core.evaluation.protocol import EXPERT, REAL_WORLD_TASKS, EvalConfig
from tap_core.experiment import (
    SCALES,
    Experiment,
    cluster,
    export,
    format_plan,
    phases,
    pipeline,
    plan,
    planning,
    run_experiment,
    shipping,
)
from tap_core.resume import resumed_step
from tap_core.sim import SHARED_SCENE
from tap_core.store import LabelStore
from tap_core.workspace import file_sha256
from tests.conftest import require_or_skip
from tests.test_experiment import RATES
from tests.test_store import pg_server as pg_server  # noqa: F401 (registers the fixture)

SCALE = "cluster_smoke"
STORES = ("test", "val")  # the run's results stores (results.db, results-val.db)
RUNS = ("stage1", "stage2", "bc")


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    """A head (no CPUs: tasks run on the workers) and two worker nodes of one CPU each; this
    process is the driver. Shut down after the module. The nodes keep shipped files in a tmp
    folder (TAP_RAY_SCRATCH, inherited by every node started here)."""
    if importlib.util.find_spec("ray") is None:
        require_or_skip("ray", "ray is not installed (optional extra [ray]); the cluster "
                               "experiment is untested here")
    import ray
    from ray.cluster_utils import Cluster

    mp = pytest.MonkeyPatch()
    mp.setenv(shipping.SCRATCH_ENV, str(tmp_path_factory.mktemp("nodes")))

    memory = 200 * 1024 ** 2
    nodes = Cluster(initialize_head=True, head_node_args={
        "num_cpus": 0, "include_dashboard": False, "object_store_memory": memory})
    for _ in range(2):
        nodes.add_node(num_cpus=1, object_store_memory=memory)
    nodes.wait_for_nodes()
    ray.init(address=nodes.address, log_to_driver=False)
    try:
        yield nodes
    finally:
        ray.shutdown()
        nodes.shutdown()
        mp.undo()


@pytest.fixture(scope="module")
def cluster_run(ray_cluster, pg_server, tmp_path_factory):
    """The cluster_smoke experiment from nothing on the 3-node cluster (every phase as Ray
    tasks, rows in PostgreSQL, files in a tmp folder: one machine's nodes share its
    filesystem), driven from a thread while this one kills a worker node twice: the one
    training Stage 1 once its first resume state is saved, and one running val trials once two
    val rows are stored. Returns the experiment, its report and the killed nodes."""
    shared = tmp_path_factory.mktemp("shared")
    exp = Experiment(scale=SCALE, out="exp", ray=ray_cluster.address, shared_dir=str(shared),
                     store=pg_server(), workers=1)  # expert attempts in batches of 2
    done: dict = {}

    def drive():
        try:
            done["report"] = run_experiment(exp)
        except BaseException as err:  # noqa: BLE001 (raised below, in the test's thread)
            done["error"] = err

    driver = threading.Thread(target=drive, name="experiment-driver", daemon=True)
    driver.start()
    stage1 = exp.root / "runs" / "stage1"

    def first_checkpoint():
        """Stage 1's first resume state and the step checkpoint of its step"""
        return saved_step(stage1) > 0 and cluster.read_attempts(stage1)

    killed = [_kill_node(ray_cluster, _wait_for(first_checkpoint, driver)[0]["node"])]
    val: list[LabelStore] = []

    def val_rows():
        """two val rows stored"""
        try:
            val[:] = val or [LabelStore(exp.store_url("val"), read_only=True)]  # creates none
            return len(val[0].episodes()) >= 2
        except Exception:  # noqa: BLE001 (its database is not there yet)
            return False

    _wait_for(val_rows, driver, poll=0.2)
    killed.append(_kill_node(ray_cluster, next(iter(ray_cluster.worker_nodes)).node_id))
    driver.join()
    if "error" in done:
        raise done["error"]
    return exp, done["report"], killed


def saved_step(run) -> int:
    """The step of a training run's resume state when the step checkpoint of that step is
    complete too (train.py saves the resume state first), else 0."""
    step = resumed_step(run)
    return step if step and all(f.is_file() for f in
                                checkpoint.paths(run / f"step-{step:08d}")) else 0


def _wait_for(what, driver: threading.Thread, poll: float = 0.05):
    """Poll `what()` until it is truthy and return it (fails once the driver has ended)."""
    while driver.is_alive():
        found = what()
        if found:
            return found
        time.sleep(poll)
    pytest.fail(f"the experiment ended before {what.__doc__}")


def _kill_node(nodes, node_id: str) -> str:
    """Kill the worker node `node_id` at once (its raylet and workers) and add a fresh one of
    one CPU, so the cluster keeps its size; returns the killed node's id."""
    node = next(n for n in nodes.worker_nodes if n.node_id == node_id)
    nodes.remove_node(node, allow_graceful=False)
    nodes.add_node(num_cpus=1, object_store_memory=200 * 1024 ** 2)
    return node_id


@pytest.fixture(scope="module")
def local_run(cluster_run, tmp_path_factory):
    """The local pipeline (SQLite, 2 worker processes) on the cluster run's data and trained
    runs (copied; their phases find their work done, so the suite runs no second collection and
    training): its own val selection and test, what the cluster's must match."""
    root = tmp_path_factory.mktemp("local") / "exp"
    for folder in ("data", "runs"):
        shutil.copytree(cluster_run[0].root / folder, root / folder)
    for selected in (root / "runs").glob("*/selected.*"):  # chosen again, here
        selected.unlink()
    exp = Experiment(scale=SCALE, out=str(root), workers=2)
    run_experiment(exp)
    return exp


def tables(exp: Experiment) -> dict:
    """What a run leaves, in structure and counts: each store's columns and rows per (model,
    task, scenario, split), the data's episodes, each training run's final step, the journal."""
    out = {}
    for name in STORES:
        df = LabelStore(exp.store_url(name)).results()
        assert df["uid"].is_unique  # every row once
        out[name] = (sorted(df.columns), df.groupby(["model", "task", "scenario", "split"])
                     .size().to_dict())
    out["data"] = {k: len(list((exp.root / "data" / k / "episodes").iterdir()))
                   for k in ("play", "other_task", "expert")}
    out["steps"] = {run: checkpoint.read_sidecar(exp.root / "runs" / run / "final.safetensors")
                    ["provenance"]["step"] for run in RUNS}
    journal = json.loads((exp.root / "phases.json").read_text())
    out["phases"] = {phase: entry["done"] for phase, entry in journal.items()}
    return out


def test_a_cluster_run_is_refused_without_a_store_or_folder_its_nodes_share(tmp_path):
    with pytest.raises(ConfigError, match="SQLite results store"):
        Experiment(out=str(tmp_path), ray="auto", shared_dir=str(tmp_path))
    with pytest.raises(ConfigError, match="--store takes a PostgreSQL URL"):
        Experiment(out=str(tmp_path), ray="auto", store=f"sqlite:///{tmp_path}/r.db")
    shipped = Experiment(out="runs/y", ray="auto", store="postgresql+psycopg://u@h/tap")
    assert Path(shipped.out).is_absolute()  # no shared folder: the files go through Ray
    assert cluster.ships(shipped.ray, shipped.shared_dir)
    assert not cluster.ships("local", None) and not cluster.ships("auto", str(tmp_path))
    with pytest.raises(ConfigError, match="not inside --shared-dir"):
        Experiment(out=str(tmp_path / "a"), ray="auto", store="postgresql+psycopg://u@h/tap",
                   shared_dir=str(tmp_path / "b"))
    exp = Experiment(out="runs/x", ray="auto", store="postgresql+psycopg://u:pw@h/tap",
                     shared_dir=str(tmp_path))
    assert exp.out == str(tmp_path.resolve() / "runs" / "x")  # inside the shared folder
    assert exp.store_url("test") == "postgresql+psycopg://u:pw@h/tap"
    assert exp.store_url("val-seed1") == "postgresql+psycopg://u:pw@h/tap_val_seed1"
    assert main(["experiment", "--out", str(tmp_path), "--ray", "auto"]) != 0


def test_the_plan_prices_the_cluster_beside_this_machine(tmp_path):
    """--plan --ray: each phase's minutes on the cluster from this machine's rates, spread
    over as many tasks as it has and the cluster takes (training runs: one per CPU, or per
    GPU when it has GPUs)."""
    exp = Experiment(scale="default", out=str(tmp_path / "none"), train_seeds=(0, 1, 2))
    rows = plan(exp, RATES)
    res = {"CPU": 8.0, "GPU": 0.0, "nodes": 4.0}
    there = {r.phase: r for r in planning.on_cluster(exp, rows, res)}
    here = {r.phase: r for r in rows}
    assert there["policies"].cluster_minutes == pytest.approx(here["policies"].minutes * 2 / 6)
    assert there["stage1"].cluster_minutes == pytest.approx(here["stage1"].minutes * 2 / 3)
    assert there["test"].cluster_minutes == pytest.approx(here["test"].minutes * 2 / 8)
    assert all(there[p].minutes == here[p].minutes for p in here)  # one machine's kept beside
    assert planning.train_slots(exp, res | {"GPU": 2.0}) == 2
    assert planning.train_slots(replace(exp, train_cpus=4.0), res) == 2
    text = format_plan(list(there.values()), RATES, cluster.describe(res))
    assert "min here" in text and "4 nodes, 8 CPUs, 0 GPUs" in text


@pytest.mark.slow
@pytest.mark.timeout(1200)  # the cluster run is this test's setup: several minutes when loaded
def test_the_experiment_on_a_cluster_leaves_what_a_local_run_leaves(cluster_run, local_run):
    """Every phase as Ray tasks on the 3-node cluster, two of its nodes killed on the way: the
    same tables (columns, rows per model/task/scenario/split), data, training steps, selection
    and journal as the local pipeline's; the policies were chosen on val, Stage 2 and BC were
    one task each, the rows name videos and traces that exist in the shared folder; the same
    command again runs nothing."""
    exp, report, _ = cluster_run
    assert report["cluster"]["nodes"] == 3 and report["cluster"]["CPU"] == 2
    assert tables(exp) == tables(local_run)
    scale = SCALES[SCALE]
    demos = sum(scale.real_world_demos if t in REAL_WORLD_TASKS else scale.simpler_demos
                for t in exp.demo_tasks)
    assert tables(exp)["data"] == {"play": 3, "other_task": 13, "expert": demos}
    pd.testing.assert_index_equal(
        pd.read_csv(exp.root / "selection.csv", index_col=0).index,
        pd.read_csv(local_run.root / "selection.csv", index_col=0).index)
    df = LabelStore(exp.store_url("test")).results()
    assert df[df.model == EXPERT]["success"].all()
    assert set(df[df.model != EXPERT]["checkpoint"]) == set(report["selected"].values())
    files = [f for col in ("video", "trace") for f in df[col].dropna()]
    assert files and all((exp.root / f).is_file() for f in files)
    for run in ("stage2", "bc"):  # one task each (no node of theirs was killed)
        attempts = cluster.read_attempts(exp.root / "runs" / run)
        assert len(attempts) == 1 and attempts[0]["resumed_from"] == 0
        assert checkpoint.read_sidecar(report["selected"][run])["selected_on"] == "val"
    rows = {name: len(LabelStore(exp.store_url(name)).results()) for name in STORES}
    tries = {run: len(cluster.read_attempts(exp.root / "runs" / run)) for run in RUNS}
    run_experiment(replace(exp, timings={}))  # resumed: every phase finds its work done
    assert {name: len(LabelStore(exp.store_url(name)).results()) for name in STORES} == rows
    assert {run: len(cluster.read_attempts(exp.root / "runs" / run)) for run in RUNS} == tries


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_a_worker_node_killed_mid_run_loses_nothing_that_finished(cluster_run, local_run):
    """After the two kills: every training run complete, Stage 1 resumed on another node from
    its last saved checkpoint (not from scratch), every planned val and test trial stored
    exactly once in PostgreSQL (the local pipeline's counts), every phase done."""
    exp, _, killed = cluster_run
    found, expected = tables(exp), tables(local_run)
    assert all(found["phases"].values()) and found["phases"] == expected["phases"]
    assert found["steps"] == {"stage1": SCALES[SCALE].stage1_steps, "stage2": 20, "bc": 20}
    stage1 = exp.root / "runs" / "stage1"
    tries = cluster.read_attempts(stage1)
    assert len(tries) >= 2 and tries[0]["node"] == killed[0] != tries[1]["node"]
    assert tries[0]["resumed_from"] == 0
    # what the killed node left, as the retry found it before writing anything: the step of
    # its resume state and its latest step checkpoint, one step (train.py saves the resume
    # state, then that step's checkpoint, and the node was killed once both were saved)
    last_saved = tries[1]["last_saved"]
    assert last_saved > 0 and tries[1]["resumed_from"] == last_saved
    sidecar = checkpoint.read_sidecar(stage1 / f"step-{last_saved:08d}")
    assert sidecar["provenance"]["step"] == last_saved
    steps = [json.loads(s)["step"] for s in (stage1 / "metrics.jsonl").read_text().splitlines()]
    every = SCALES[SCALE].eval_every  # each step's line once: the resumed run went on from it
    assert steps == list(range(every, SCALES[SCALE].stage1_steps + 1, every))
    for name in STORES:  # each planned trial once: the killed node's were run again
        df = LabelStore(exp.store_url(name)).results()
        assert df["uid"].is_unique and len(df) == sum(expected[name][1].values())


def test_shipped_files_stay_inside_their_folder_and_under_the_limit(tmp_path, monkeypatch):
    """What a cluster without a shared folder ships: a folder's files as tar bytes (the JSON
    files naming the receiver's paths), unpacked only inside their destination; a tar with a
    member outside it, or a shipment over TAP_SHIP_LIMIT_MB, refused by name."""
    import io
    import tarfile

    run = tmp_path / "node" / "run"
    (run / "sub").mkdir(parents=True)
    (run / "sub" / "w.bin").write_bytes(b"\0" * 1000)
    (run / "meta.json").write_text(json.dumps({"data": str(tmp_path / "node" / "data")}))
    data = shipping.pack(run, "the run", rewrite={str(tmp_path / "node"): "/driver/exp"})
    got = shipping.unpack(data, tmp_path / "home")
    assert sorted(got) == ["meta.json", "sub/w.bin"]
    assert json.loads((tmp_path / "home" / "meta.json").read_text()) == {
        "data": "/driver/exp/data"}
    assert (tmp_path / "home" / "sub" / "w.bin").read_bytes() == b"\0" * 1000
    assert shipping.pack(run, "the run", ["sub/w.bin", "none"]) != data
    episode = tmp_path / "data" / "episodes" / "e1"  # kept whole: meta.json marks it done
    episode.mkdir(parents=True)
    for name in ("actions.npy", "meta.json", "states.npy"):
        (episode / name).write_text(name)
    into = tmp_path / "driver"
    assert sorted(shipping.unpack(
        shipping.pack(tmp_path / "data", "episodes"), into,
        keep=lambda name: not (into / "episodes" / "e1" / "meta.json").is_file())) == [
        "episodes/e1/actions.npy", "episodes/e1/meta.json", "episodes/e1/states.npy"]
    evil = io.BytesIO()
    with tarfile.open(fileobj=evil, mode="w") as tar:
        info = tarfile.TarInfo("../outside.txt")
        info.size = 1
        tar.addfile(info, io.BytesIO(b"x"))
    with pytest.raises(ConfigError, match="not a plain file inside"):
        shipping.unpack(evil.getvalue(), tmp_path / "home")
    assert not (tmp_path / "outside.txt").exists()
    with pytest.raises(ConfigError, match="not inside"):
        shipping.write_files({"../x.npz": b"x"}, tmp_path / "home")
    monkeypatch.setenv(shipping.LIMIT_ENV, "0.0005")  # 524 bytes
    with pytest.raises(shipping.ShipLimitError, match="give --shared-dir"):
        shipping.pack(run, "the run")


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_without_a_shared_folder_the_files_travel_through_ray(cluster_run, ray_cluster,
                                                              pg_server, tmp_path):
    """On the cluster run's cluster, a node with one (declared) GPU added, an experiment of
    no --shared-dir: its play sessions' episodes come home whole, the shared run's; its Stage 2
    training task (its expert data and Stage 1 checkpoint shipped
    in from the driver's folder only) runs on the GPU node and records the device it chose
    there; its node is killed once a resume state came home, and the retry (on a new GPU node)
    resumes from that state; its run's folder comes back whole, from the same episodes as the
    shared-folder run's Stage 2, its JSON naming the driver's paths. Its trials' traces come back beside their rows, the rows
    those of the shared-folder run; the grounding table reads them from a PostgreSQL run's
    folder; the shared-folder run's fixtures export from its PostgreSQL store."""
    import torch

    shared_exp = cluster_run[0]
    gpu = ray_cluster.add_node(num_cpus=1, num_gpus=1, object_store_memory=200 * 1024 ** 2)
    ray_cluster.wait_for_nodes()
    exp = Experiment(scale=SCALE, out=str(tmp_path / "exp"), ray=ray_cluster.address,
                     store=pg_server(), workers=1, grounding=True)
    assert cluster.ships(exp.ray, exp.shared_dir)
    with cluster.collection_on_ray(ship=True):  # play sessions' episodes shipped home
        phases.collect_play_phase(exp)
    played, there = (sorted(p.relative_to(r) for p in r.rglob("*") if p.is_file())
                     for r in (exp.root / "data" / "play", shared_exp.root / "data" / "play"))
    assert played == there and len(played) > 3  # every episode whole, as the shared run's
    for rel in (p for p in played if p.name == "states.npy"):
        assert ((exp.root / "data" / "play" / rel).read_bytes()
                == (shared_exp.root / "data" / "play" / rel).read_bytes())
    shutil.copytree(shared_exp.root / "data" / "expert", exp.root / "data" / "expert")
    for f in checkpoint.paths(shared_exp.root / "runs" / "stage1" / "final"):
        (exp.root / "runs" / "stage1").mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, exp.root / "runs" / "stage1" / f.name)
    steps = 200  # ten times the scale's: several resume states come home (one a second, the
    # pusher's pace) before it ends, even on a quiet machine where 40 steps took 2 s
    plans = {"stage2": replace(exp.trains()["stage2"], steps=steps)}
    done: dict = {}

    def drive():
        try:
            phases.train_all(exp, plans, workers=1)
        except BaseException as err:  # noqa: BLE001 (raised below, in the test's thread)
            done["error"] = err

    driver = threading.Thread(target=drive, name="shipped-training", daemon=True)
    driver.start()
    run = exp.root / "runs" / "stage2"

    def sent_home():
        """a resume state sent home to the driver's folder while the task trains"""
        return resumed_step(run) > 0 and saved_step(run) == resumed_step(run)

    _wait_for(sent_home, driver, poll=0.1)
    ray_cluster.remove_node(gpu, allow_graceful=False)  # the retry needs a GPU node: a new one
    gpu2 = ray_cluster.add_node(num_cpus=1, num_gpus=1, object_store_memory=200 * 1024 ** 2)
    driver.join()
    if "error" in done:
        raise done["error"]
    first, line = cluster.read_attempts(run)
    assert (first["node"], line["node"]) == (gpu.node_id, gpu2.node_id)  # each on a GPU node
    assert first["resumed_from"] == 0 and line["shipped"] and line["ray_gpus"] == ["0"]
    assert line["device"] == ("cuda" if torch.cuda.is_available() else "cpu")
    assert line["scratch"].startswith(os.environ[shipping.SCRATCH_ENV])  # its node's folder
    # resumed on the new node from the state the lost one sent home: its last checkpoint
    assert 0 < line["resumed_from"] == line["last_saved"] < steps
    metrics = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert metrics == list(range(10, steps + 1, 10))  # each step's line once
    final, theirs = (checkpoint.read_sidecar(r / "final.safetensors")["provenance"]
                     for r in (run, shared_exp.root / "runs" / "stage2"))
    assert final["step"] == steps and "tap-ray" not in json.dumps(final)  # the driver's paths
    assert final["data"]["roots"] == [str(exp.root / "data" / "expert")]
    assert final["train_config"]["init_from"] == str(exp.root / "runs" / "stage1" /
                                                     "final.safetensors")
    drop = {"roots"}  # the same episodes arrived as the shared-folder run read
    assert ({k: v for k, v in final["data"].items() if k not in drop}
            == {k: v for k, v in theirs["data"].items() if k not in drop})
    assert (checkpoint.read_sidecar(run / "final.safetensors")["weights_sha256"]
            == file_sha256(run / "final.safetensors"))  # arrived whole
    assert sorted(p.name for p in run.glob("step-*.safetensors")) == [
        f"step-{k:08d}.safetensors" for k in range(10, steps + 1, 10)]
    bc = LabelStore(shared_exp.store_url("test")).results()
    task, shared = REAL_WORLD_TASKS[0], next(iter(SHARED_SCENE))
    cfg = EvalConfig(models={"standard_bc": str(shared_exp.root / "runs" / "bc" /
                                                "selected.safetensors")},
                     tasks=[task, shared], scenarios=["standard"], trials=1,
                     workers=1, split="test", store_url=exp.store_url("test"),
                     keep_videos="all")
    df = phases.evaluate_for(exp, cfg)
    assert len(df) == 2 and df["uid"].is_unique
    for rel in (f for col in ("video", "trace") for f in df[col]):
        assert (exp.root / rel).is_file()  # shipped home beside the store's eval folder
    cols = ["uid", "success", "partial", "steps", "instruction"]
    mine = df[df.task == task][cols].reset_index(drop=True)
    there = bc[bc.uid.isin(mine.uid)][cols].reset_index(drop=True)
    pd.testing.assert_frame_equal(mine, there, check_dtype=False)
    grounding = pipeline.grounding_episodes(exp, df)
    assert list(grounding["task"]) == [shared] and grounding["named"].notna().all()
    dest = tmp_path / "fixtures"
    export.export_fixtures(shared_exp, dest)
    exported = LabelStore(f"sqlite:///{dest / 'results.db'}").results()
    assert sorted(exported["uid"]) == sorted(bc["uid"])
    assert all((dest / f).is_file() for f in exported["trace"].dropna())
