"""Benchmarks of `tap experiment --ray`: what Ray adds per task on a local multi-node cluster
(ray.cluster_utils.Cluster, every raylet on this machine), and with TAP_BENCH_POSTGRES (a
PostgreSQL URL whose user may create databases) the smoke experiment's wall time on 1, 2 and
3 worker nodes of one CPU each beside the local-process run, and on 2 nodes with its files
shipped through the object store (no --shared-dir); and how fast a folder ships."""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import sqlalchemy as sa

from tap_core.bench import BenchOptions
from tap_core.experiment import Experiment, cluster, run_experiment, shipping

POSTGRES_ENV = "TAP_BENCH_POSTGRES"  # a server URL: the smoke runs' rows go to fresh databases
OBJECT_STORE = 200 * 1024 ** 2  # bytes of object store per node


def _noop(x: int) -> int:
    return x


def start_cluster(workers: int):
    """A head without CPUs and `workers` nodes of one CPU, this process its driver."""
    ray = cluster.ray_module()
    from ray.cluster_utils import Cluster  # heavy: ray

    nodes = Cluster(initialize_head=True, head_node_args={
        "num_cpus": 0, "include_dashboard": False, "object_store_memory": OBJECT_STORE})
    for _ in range(workers):
        nodes.add_node(num_cpus=1, object_store_memory=OBJECT_STORE)
    nodes.wait_for_nodes()
    ray.init(address=nodes.address, log_to_driver=False)
    return nodes


def stop_cluster(nodes) -> None:
    """Disconnect this driver and stop every node of `nodes`."""
    cluster.ray_module().shutdown()
    nodes.shutdown()


def task_overhead(n: int) -> dict[str, float]:
    """Milliseconds per empty task on the running cluster: `n` submitted at once (throughput,
    after a warm-up that starts the workers) and one after another (a round trip each)."""
    ray = cluster.ray_module()
    remote = ray.remote(num_cpus=1)(_noop)
    ray.get([remote.remote(i) for i in range(4)])  # the workers exist now
    t = time.perf_counter()
    ray.get([remote.remote(i) for i in range(n)])
    batch = (time.perf_counter() - t) / n
    t = time.perf_counter()
    for i in range(max(1, n // 5)):
        ray.get(remote.remote(i))
    serial = (time.perf_counter() - t) / max(1, n // 5)
    return {"cluster.task_ms.batch": round(batch * 1000, 2),
            "cluster.task_ms.round_trip": round(serial * 1000, 2)}


def _unpacked_files(data: bytes) -> int:
    """Unpack shipped bytes on a worker node (its scratch folder); returns the files."""
    node = shipping.node_dir(cluster.ray_module().get_runtime_context().get_node_id())
    dest = node / "bench" / str(time.time_ns())
    try:
        return len(shipping.unpack(data, dest))
    finally:
        shutil.rmtree(dest, ignore_errors=True)


def shipping_rate(tmp: Path, mb: int) -> dict[str, float]:
    """MB/s of shipping a folder of `mb` MB (16 files of random bytes) to a worker node: pack
    here, put in the object store, unpacked there (one task), end to end."""
    ray = cluster.ray_module()
    folder = tmp / "ship"
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(16):
        (folder / f"f{i:02d}.bin").write_bytes(os.urandom(mb * 1024 ** 2 // 16))
    remote = ray.remote(num_cpus=1)(_unpacked_files)
    ray.get(remote.remote(shipping.pack(folder, "warm-up", ["f00.bin"])))
    t = time.perf_counter()
    ref = ray.put(shipping.pack(folder, "the bench folder"))
    files = ray.get(remote.remote(ref))
    seconds = time.perf_counter() - t
    assert files == 16
    return {"cluster.ship_mb_s": round(mb / seconds, 1)}


def fresh_database(base: str, name: str) -> str:
    """A new, empty database `name` on the server of `base` (dropped first if it exists)."""
    url = sa.make_url(base)
    admin = sa.create_engine(url.set(database="postgres"), isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        for db in conn.execute(sa.text("SELECT datname FROM pg_database WHERE datname LIKE "
                                       ":p"), {"p": f"{name}%"}).scalars():
            conn.exec_driver_sql(f'DROP DATABASE "{db}"')
        conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
    admin.dispose()
    return url.set(database=name).render_as_string(hide_password=False)


def smoke_seconds(tmp: Path, base: str, scale: str = "smoke") -> dict[str, float]:
    """Wall seconds of the `scale` experiment from nothing: locally (2 worker processes) and on
    1, 2 and 3 worker nodes of one CPU each."""
    out = {}
    t = time.perf_counter()
    run_experiment(Experiment(scale=scale, out=str(tmp / "local"), workers=2))
    out["cluster.smoke_s.local"] = round(time.perf_counter() - t, 1)
    os.environ.setdefault(shipping.SCRATCH_ENV, str(tmp / "nodes"))  # the nodes' caches: tmp
    for workers, shipped in ((1, False), (2, False), (3, False), (2, True)):
        nodes = start_cluster(workers)
        name = f"nodes{workers}" + ("_shipped" if shipped else "")
        try:
            store = fresh_database(base, f"tap_bench_{name}")
            t = time.perf_counter()
            run_experiment(Experiment(scale=scale, out=str(tmp / name), ray=nodes.address,
                           shared_dir=None if shipped else str(tmp), store=store, workers=2))
            out[f"cluster.smoke_s.{name}"] = round(time.perf_counter() - t, 1)
        finally:
            stop_cluster(nodes)
    return out


def bench(args: BenchOptions) -> dict[str, float]:
    """cluster.task_ms.*: milliseconds Ray adds per task on a 2-node local cluster (batch:
    many at once; round_trip: one at a time); cluster.ship_mb_s: MB/s a folder ships to a
    node through the object store; with TAP_BENCH_POSTGRES and without --quick,
    cluster.smoke_s.*: the smoke experiment's wall seconds locally, on 1-3 nodes and on 2
    nodes with its files shipped (nodes2_shipped)."""
    nodes = start_cluster(2)
    try:
        out = task_overhead(40 if args.quick else 200)
        with tempfile.TemporaryDirectory(prefix="tap-bench-ship-") as tmp:
            out |= shipping_rate(Path(tmp), 16 if args.quick else 64)
    finally:
        stop_cluster(nodes)
    base = os.environ.get(POSTGRES_ENV)
    if base and not args.quick:
        with tempfile.TemporaryDirectory(prefix="tap-bench-cluster-") as tmp:
            out |= smoke_seconds(Path(tmp), base)
    return out
