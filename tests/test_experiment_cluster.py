"""`tap experiment --ray`: the experiment on a real multi-node Ray cluster
(ray.cluster_utils.Cluster: a head without CPUs and two worker nodes of one CPU each, their
raylets on this machine, sharing its filesystem as the --shared-dir) with its rows in
PostgreSQL; it leaves what a local run leaves, and survives a worker node killed mid-run.
Both run the cluster_smoke scale (smoke with one scenario and one candidate checkpoint)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import threading
import time
from dataclasses import replace

import pandas as pd
import pytest

from tap_core import checkpoint
from tap_core.cli import main
from tap_core.errors import ConfigError
from tap_core.evaluation.protocol import EXPERT, REAL_WORLD_TASKS
from tap_core.experiment import (
    SCALES,
    Experiment,
    cluster,
    format_plan,
    plan,
    planning,
    run_experiment,
)
from tap_core.store import LabelStore
from tests.conftest import require_or_skip
from tests.test_experiment import RATES
from tests.test_store import pg_server as pg_server  # noqa: F401 (registers the fixture)

SCALE = "cluster_smoke"
STORES = ("test", "val")  # the run's results stores (results.db, results-val.db)
RUNS = ("stage1", "stage2", "bc")


@pytest.fixture(scope="module")
def ray_cluster():
    """A head (no CPUs: tasks run on the workers) and two worker nodes of one CPU each; this
    process is the driver. Shut down after the module."""
    if importlib.util.find_spec("ray") is None:
        require_or_skip("ray", "ray is not installed (optional extra [ray]); the cluster "
                               "experiment is untested here")
    import ray
    from ray.cluster_utils import Cluster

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


@pytest.fixture(scope="module")
def cluster_run(ray_cluster, pg_server, tmp_path_factory):
    """The cluster_smoke experiment from nothing on the 3-node cluster: every phase as Ray
    tasks, rows in PostgreSQL, files in the shared folder (a tmp folder: one machine's nodes
    share its filesystem). Returns the experiment and its report."""
    shared = tmp_path_factory.mktemp("shared")
    exp = Experiment(scale=SCALE, out="exp", ray=ray_cluster.address, shared_dir=str(shared),
                     store=pg_server(), workers=2)
    return exp, run_experiment(exp)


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
    with pytest.raises(ConfigError, match="give --shared-dir"):
        Experiment(out=str(tmp_path), ray="auto", store="postgresql+psycopg://u@h/tap")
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


def test_the_experiment_on_a_cluster_leaves_what_a_local_run_leaves(ray_cluster, cluster_run,
                                                                   local_run):
    """Every phase as Ray tasks on the 3-node cluster: the same tables (columns, rows per
    model/task/scenario/split), data, training steps, selection and journal as the local
    pipeline's; the policies were chosen on val, each training run was one task, the rows name
    videos and traces that exist in the shared folder; the same command again runs nothing."""
    exp, report = cluster_run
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
    for run in RUNS:
        attempts = cluster.read_attempts(exp.root / "runs" / run)
        assert len(attempts) == 1 and attempts[0]["resumed_from"] == 0  # one task, no resume
    for run in ("stage2", "bc"):
        assert checkpoint.read_sidecar(report["selected"][run])["selected_on"] == "val"
    rows = {name: len(LabelStore(exp.store_url(name)).results()) for name in STORES}
    run_experiment(replace(exp, timings={}))  # resumed: every phase finds its work done
    assert {name: len(LabelStore(exp.store_url(name)).results()) for name in STORES} == rows
    assert len(cluster.read_attempts(exp.root / "runs" / "stage1")) == 1


def _wait_for(what, timeout: float, poll: float = 0.05):
    """Poll `what()` until it is truthy; returns it (fails the test after `timeout`)."""
    end = time.time() + timeout
    while time.time() < end:
        found = what()
        if found:
            return found
        time.sleep(poll)
    pytest.fail(f"waited {timeout:.0f} s for {what.__doc__}")


def _kill_node_of(nodes, node_id: str) -> None:
    """Kill the worker node `node_id` at once (its raylet and workers), then add a fresh one
    of one CPU, so the cluster keeps its size."""
    node = next(n for n in nodes.worker_nodes if n.node_id == node_id)
    nodes.remove_node(node, allow_graceful=False)
    nodes.add_node(num_cpus=1, object_store_memory=200 * 1024 ** 2)


def test_a_worker_node_killed_mid_run_loses_nothing_that_finished(
        ray_cluster, pg_server, cluster_run, local_run, tmp_path, monkeypatch):
    """The node training Stage 1 is killed once its first checkpoint is saved, and a node
    running val trials is killed during the selection: the lost tasks run again elsewhere,
    Stage 1 resumes from its last saved checkpoint on another node, every training run
    completes and every result row is stored exactly once (the local run's counts)."""
    monkeypatch.setitem(SCALES, SCALE, replace(SCALES[SCALE], stage1_steps=80))  # time to kill
    root = tmp_path / "exp"
    shutil.copytree(cluster_run[0].root / "data", root / "data")  # the data phases: done
    exp = Experiment(scale=SCALE, out="exp", ray=ray_cluster.address, shared_dir=str(tmp_path),
                     store=pg_server(), workers=2)
    errors: list[BaseException] = []

    def drive():
        try:
            run_experiment(exp)
        except BaseException as err:  # noqa: BLE001 (reported by the test)
            errors.append(err)

    driver = threading.Thread(target=drive, name="experiment-driver")
    driver.start()
    stage1 = root / "runs" / "stage1"

    def first_checkpoint():
        """Stage 1's first checkpoint"""
        return list(stage1.glob("step-*.safetensors")) and cluster.read_attempts(stage1)

    attempts = _wait_for(first_checkpoint, timeout=240)
    _kill_node_of(ray_cluster, attempts[0]["node"])
    val = None

    def val_rows():
        """some val rows stored"""
        nonlocal val
        try:
            val = val or LabelStore(exp.store_url("val"))
            return len(val.episodes()) >= 2
        except Exception:  # noqa: BLE001 (not created yet)
            return False

    _wait_for(val_rows, timeout=240, poll=0.2)
    busy = [n for n in ray_cluster.worker_nodes]  # both run val trials now
    _kill_node_of(ray_cluster, busy[0].node_id)
    driver.join(timeout=300)
    assert not driver.is_alive() and not errors, errors
    found = tables(exp)
    expected = tables(local_run)
    assert found["phases"] == expected["phases"] and all(found["phases"].values())
    assert found["test"] == expected["test"] and found["val"] == expected["val"]
    assert found["steps"] == {"stage1": 80, "stage2": 20, "bc": 20}
    tries = cluster.read_attempts(stage1)
    assert len(tries) >= 2 and tries[1]["node"] != tries[0]["node"]
    assert tries[-1]["resumed_from"] == tries[-1]["last_saved"] > 0  # from its last checkpoint
    metrics = [json.loads(s)["step"] for s in (stage1 / "metrics.jsonl").read_text().splitlines()]
    assert metrics[-1] == 80 and tries[-1]["resumed_from"] in metrics
    for name in STORES:  # PostgreSQL holds each planned trial once
        df = LabelStore(exp.store_url(name)).results()
        assert len(df) == sum(expected[name][1].values()) and df["uid"].is_unique
