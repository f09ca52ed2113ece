"""Process pools that are safe to start from anywhere (CLI, tests, Streamlit pages).

`spawn` children re-import the parent's `__main__`. Inside Streamlit (and after
AppTest) `__main__` is a page script, which a child would then re-run. While the
pool starts its workers, `__main__` is swapped for an empty module, and the
workers are made single-threaded (one process per core: N processes with N BLAS /
OpenMP threads each oversubscribe the cores and run several times slower)."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import sys
import types
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def neutral_main() -> Iterator[None]:
    """While workers start: `__main__` is an empty module (children import nothing) and the
    thread-count variables they inherit are 1."""
    original = sys.modules.get("__main__")
    saved = {k: os.environ.get(k) for k in THREAD_VARS}
    sys.modules["__main__"] = types.ModuleType("__main__")
    os.environ.update({k: "1" for k in THREAD_VARS})
    try:
        yield
    finally:
        if original is not None:
            sys.modules["__main__"] = original
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def start_pool(workers: int, initializer: Callable[[], None] | None = None
               ) -> ProcessPoolExecutor:
    """A spawn-context ProcessPoolExecutor whose workers are all started now, while
    `__main__` is neutral; the caller shuts it down."""
    with neutral_main():
        pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                   initializer=initializer)
        for future in [pool.submit(_noop) for _ in range(workers)]:
            future.result()
    return pool


@contextlib.contextmanager
def process_pool(workers: int, initializer: Callable[[], None] | None = None
                 ) -> Iterator[ProcessPoolExecutor]:
    """`start_pool` as a context manager: shut down (pending jobs cancelled) on exit."""
    pool = start_pool(workers, initializer)
    try:
        yield pool
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def available_cores() -> int:
    """The cores this process may run on (its affinity mask, as taskset and cgroups set it)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _noop() -> None:
    return None


@contextlib.contextmanager
def torch_threads(n: int):
    """Run a block with `n` intra-op threads, then restore the previous setting. One thread
    suits single-frame attribution at 128x128 on a shared machine: little parallel work per
    op, and an oversubscribed thread pool can be ten times slower."""
    import torch  # heavy: only callers that attribute or train pay for it

    before = torch.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    try:
        yield
    finally:
        torch.set_num_threads(before)
