"""What another machine's physics does to the fixtures (docs/development.md quotes it).

    .venv/bin/python scripts/physics_jitter.py drift [JITTER] [EVERY]
    .venv/bin/python scripts/physics_jitter.py closed-loop [JITTER] [EVERY]

`drift` drives the stored actions of every fixture failure open loop, with TAP_PHYSICS_JITTER
off and at JITTER (default 1e-9), and prints the gap from the stored trace (end effector and
objects, the replay checker's measure) at the trace's last step and at its worst, median and
max in mm. `closed-loop` rolls out every fixture episode's own policy (or expert) again with
the jitter on and prints each model × task's success rate beside the stored one and its Wilson
interval. EVERY > 1 takes every EVERY-th episode. Two processes; the fixtures stay untouched."""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tap_core.errors import TapError
from tap_core.evaluation.replay import replay_source, with_states
from tap_core.evaluation.tables import wilson
from tap_core.sim.jitter import JITTER_VAR
from tap_core.store import LabelStore, read_results
from tap_core.workspace import FIXTURES


def _episodes(failures_only: bool, every: int) -> list[dict]:
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copy2(FIXTURES / "results.db", Path(tmp) / "results.db")
        url = f"sqlite:///{Path(tmp) / 'results.db'}"
        df = read_results(url)
        if failures_only:
            df = df[~df["success"].astype(bool)]
        store = LabelStore(url, read_only=True)
        episodes = [store.episode(int(i)) for i in df["id"].sort_values().tolist()[::every]]
        store.close()
    return episodes


def _gaps(new, old) -> np.ndarray:
    """Per step: the largest coordinate gap of the end effector or any object, in m."""
    gaps = [np.abs(new.ee_pos - old.ee_pos).max(axis=1)]
    gaps += [np.abs(new.object_pos[k] - v).max(axis=1) for k, v in old.object_pos.items()
             if k in new.object_pos]
    return np.max(gaps, axis=0)


def _drift(job: tuple[dict, float]) -> tuple[float, float] | str:
    episode, jitter = job
    os.environ[JITTER_VAR] = repr(jitter)
    try:
        src = replay_source(episode, [FIXTURES])
        new, _, _, _ = with_states(src)
    except TapError as err:
        return f"episode {episode['id']}: {err}"
    gaps = _gaps(new, src.trace)
    return float(gaps[-1]), float(gaps.max())


def _closed_loop(job: tuple[dict, float]) -> bool | str:
    episode, jitter = job
    os.environ[JITTER_VAR] = repr(jitter)
    try:
        _, _, success, _ = with_states(replay_source(episode, [FIXTURES]), closed_loop=True)
    except TapError as err:
        return f"episode {episode['id']}: {err}"
    return bool(success)


def _run(fn, jobs: list, desc: str) -> list:
    with ProcessPoolExecutor(2) as pool:
        return list(tqdm(pool.map(fn, jobs, chunksize=4), total=len(jobs), desc=desc))


def drift(jitter: float, every: int) -> None:
    episodes = _episodes(failures_only=True, every=every)
    print(f"{len(episodes)} fixture failures, stored actions driven open loop")
    for scale in (0.0, jitter):
        out = _run(_drift, [(ep, scale) for ep in episodes], f"jitter {scale:g}")
        errors = [o for o in out if isinstance(o, str)]
        end, worst = (1e3 * np.array([o[i] for o in out if not isinstance(o, str)])
                      for i in (0, 1))
        print(f"jitter {scale:g}: at the last step median {np.median(end):.2f} mm, 90th "
              f"percentile {np.percentile(end, 90):.1f} mm, max {end.max():.0f} mm; worst step "
              f"median {np.median(worst):.2f} mm, max {worst.max():.0f} mm; over 1 mm (warned) "
              f"{int((worst >= 1).sum())}, over 10 mm (refused) {int((worst >= 10).sum())} of "
              f"{len(worst)}; errors {len(errors)}")
        for line in errors:
            print(f"  {line}")


def closed_loop(jitter: float, every: int) -> None:
    episodes = _episodes(failures_only=False, every=every)
    out = _run(_closed_loop, [(ep, jitter) for ep in episodes], f"closed loop, jitter {jitter:g}")
    cells: dict[tuple[str, str], list[tuple[bool, bool]]] = {}
    for ep, got in zip(episodes, out, strict=True):
        if isinstance(got, str):
            print(f"  {got}")
            continue
        cells.setdefault((ep["model"], ep["task"]), []).append((bool(ep["success"]), got))
    print(f"{len(episodes)} fixture episodes rolled out closed loop with {JITTER_VAR}={jitter:g}")
    print("| model | task | n | stored % [Wilson 95%] | jittered % | inside | same outcome |")
    print("|---|---|---|---|---|---|---|")
    for (model, task), pairs in sorted(cells.items()):
        stored, again = (sum(p[i] for p in pairs) for i in (0, 1))
        n = len(pairs)
        lo, hi = wilson(stored, n)
        rate = 100 * again / n
        print(f"| {model} | {task} | {n} | {100 * stored / n:.0f} [{lo:.0f}, {hi:.0f}] | "
              f"{rate:.0f} | {'yes' if lo - 1e-6 <= rate <= hi + 1e-6 else 'no'} | "
              f"{sum(a == b for a, b in pairs)} of {n} |")


if __name__ == "__main__":
    what, *rest = sys.argv[1:] or ["drift"]
    scale = float(rest[0]) if rest else 1e-9
    step = int(rest[1]) if len(rest) > 1 else 1
    {"drift": drift, "closed-loop": closed_loop}[what](scale, step)
