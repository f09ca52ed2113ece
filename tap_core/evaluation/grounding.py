"""Instruction grounding: does a policy go for the object its instruction names?

Read from a rollout's trace, so every stored evaluation episode can be scored again:

- **first move**: the direction of the end-effector's first move in the table plane (from its
  start to where it first lies `FIRST_MOVE_M` away) against the direction from its start to
  each object on the table; the object within the smallest angle is where it first went;
- **lowest point**: the object nearest (in the table plane) the end-effector where it was
  lowest, which for a pick is where it grasped or tried to.

The named object is the trace's `target` role (the task's source); the named pair is it and
the task's destination, which the instruction names too. The grounding scenario
puts every object of `SHARED_SCENE_TASKS` on one table (the `shared_<task>` tasks), so that
the scene no longer tells the task and only the instruction can: the score there is the share
of episodes whose first move and lowest point are nearest the named object, and whose lowest
point is nearest either object of the named pair (a policy that reads the instruction but goes
down at the destination without the source scores there). Distractors are left out of the
candidates; they are never named.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from tap_core.data.trace import load_trace
from tap_core.errors import SimError
from tap_core.evaluation.replay.source import stored_file
from tap_core.evaluation.stats import TRAIN_SEED, mcnemar
from tap_core.evaluation.tables.success import wilson
from tap_core.evaluation.tables.train_seeds import (
    ARM_PAIRS,
    PAIRED_COLUMNS,
    UNTAGGED,
    paired_rows,
    seed_interval,
    with_train_seeds,
)
from tap_core.failures.queue import url_roots
from tap_core.sim import SHARED_SCENE, task_class

FIRST_MOVE_M = 0.02  # how far (m, table plane) the end-effector goes before its move counts


def grounding_of(trace) -> dict:
    """{named, first_move, lowest}: the named object, and the object nearest the trace's first
    move and lowest point (first_move None if the end-effector never moved FIRST_MOVE_M)."""
    roles = {n: r for n, r in trace.roles.items() if r != "distractor" and n in trace.object_pos}
    named = next((n for n, r in roles.items() if r == "target"), None)
    names = list(roles)
    ee = np.asarray(trace.ee_pos, dtype=np.float64)
    start = ee[0, :2]
    moved = np.linalg.norm(ee[:, :2] - start, axis=1) >= FIRST_MOVE_M
    first = None
    if moved.any() and names:
        step = ee[int(np.argmax(moved)), :2] - start
        to = np.stack([trace.object_pos[n][0, :2] for n in names]) - start
        cos = to @ step / (np.linalg.norm(to, axis=1) * np.linalg.norm(step) + 1e-12)
        first = names[int(np.argmax(cos))]
    low = int(np.argmin(ee[:, 2]))
    lowest = None
    if names:
        at = np.stack([trace.object_pos[n][low, :2] for n in names])
        lowest = names[int(np.argmin(np.linalg.norm(at - ee[low, :2], axis=1)))]
    return {"named": named, "first_move": first, "lowest": lowest}


def grounding_rows(df: pd.DataFrame, roots: Sequence[Path]) -> pd.DataFrame:
    """One row per stored episode of `df` (read_results rows) whose trace is found inside
    `roots`: model, task, scenario, seed, trial, success, the named object and the task's
    destination (None for a task this code does not know), where the first move and the lowest
    point went, whether each is the named object, and whether the lowest point is either object
    of the named pair."""
    rows = []
    for ep in df.to_dict(orient="records"):
        path = stored_file(ep.get("trace"), roots)
        if path is None:
            continue
        g = grounding_of(load_trace(path))
        try:
            destination = task_class(str(ep.get("task"))).destination
        except SimError:  # a store is a file like any other
            destination = None
        rows.append({k: ep.get(k) for k in EPISODE_COLUMNS} | g | {
            "destination": destination, "first_move_named": g["first_move"] == g["named"],
            "lowest_named": g["lowest"] == g["named"],
            "lowest_on_pair": g["lowest"] is not None and g["lowest"] in (g["named"],
                                                                          destination)})
    return pd.DataFrame(rows, columns=[*EPISODE_COLUMNS, "named", "destination", "first_move",
                                       "lowest", "first_move_named", "lowest_named",
                                       "lowest_on_pair"])


EPISODE_COLUMNS = ("model", "task", "scenario", "seed", "trial", "success")
SHARES = (("first_move_named", "first_move"), ("lowest_named", "lowest"),
          ("lowest_on_pair", "lowest_pair"),
          ("success", "success"))  # column of grounding_rows -> its name in the table
TABLE_FILE = "grounding.csv"  # a run's grounding table (`tap experiment --grounding`)


def grounding_table(rows: pd.DataFrame) -> pd.DataFrame:
    """Per model and task (and both tasks together, task "all"): episodes, and the percentage
    of first moves and of lowest points on the named object, of lowest points on the named pair
    and of successes, each with its 95% interval. Models named with a training seed
    (`tables.seeded_name`) are pooled into their arm: its across-seed mean with the
    hierarchical interval (seeds, then episodes) and each seed's value (`<share>_per_seed`,
    JSON); any other model is one run, with a Wilson interval."""
    rows = with_train_seeds(rows)
    out = []
    for (model, task), g in pd.concat([rows, rows.assign(task="all")]).groupby(
            ["model", "task"], sort=True):
        seeded = UNTAGGED not in set(g[TRAIN_SEED])
        row = {"model": model, "task": task, "episodes": len(g),
               "seeds": g[TRAIN_SEED].nunique() if seeded else 1}
        for col, name in SHARES:
            hits = g[col].astype(bool)
            if seeded:
                iv = seed_interval(g.assign(**{col: hits}), col)
                pct, low, high = 100 * iv.mean, 100 * iv.low, 100 * iv.high
                per_seed = json.dumps({str(k): round(100 * v, 1) for k, v in iv.per_seed.items()})
            else:
                pct, (low, high), per_seed = 100 * hits.mean(), wilson(int(hits.sum()), len(g)), ""
            row |= {f"{name}_pct": round(pct, 1), f"{name}_low": round(low, 1),
                    f"{name}_high": round(high, 1), f"{name}_per_seed": per_seed}
        out.append(row)
    return pd.DataFrame(out)


def grounding_markdown(table: pd.DataFrame) -> str:
    """The grounding table as Markdown: per model and task, each share with its interval, and
    for an arm over training seeds each seed's value."""
    if table.empty:
        return ""
    def cell(r, name):
        text = (f"{getattr(r, name + '_pct'):.0f}% [{getattr(r, name + '_low'):.0f}, "
                f"{getattr(r, name + '_high'):.0f}]")
        per_seed = getattr(r, name + "_per_seed", "")
        if isinstance(per_seed, str) and per_seed:
            text += " (" + ", ".join(f"s{k} {v:.0f}" for k, v in json.loads(per_seed).items()
                                     ) + ")"
        return text

    lines = ["| model | task | seeds | episodes | first move on the named object | lowest "
             "point on it | lowest point on the named pair | success |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r.model} | {r.task} | {getattr(r, 'seeds', 1)} | {r.episodes} | "
              f"{cell(r, 'first_move')} | {cell(r, 'lowest')} | {cell(r, 'lowest_pair')} | "
              f"{cell(r, 'success')} |" for r in table.itertuples()]
    return "\n".join(lines)


def grounding_paired(rows: pd.DataFrame) -> pd.DataFrame:
    """McNemar of each pair of arms (`tables.ARM_PAIRS`, where both are in `rows`) on the same
    shared-table episodes, per training seed and pooled: whether the first move, and whether
    the lowest point, is on the named object (`tables.PAIRED_COLUMNS`; episodes "shared table,
    first move" / "shared table, lowest point")."""
    rows = with_train_seeds(rows)
    out = []
    for a, b in ARM_PAIRS:
        left, right = rows[rows["model"] == a], rows[rows["model"] == b]
        if left.empty or right.empty:
            continue
        for col, name in (("first_move_named", "first move"), ("lowest_named", "lowest point")):
            out += paired_rows(mcnemar(left, right, value=col), f"shared table, {name}", a, b)
    return pd.DataFrame(out, columns=list(PAIRED_COLUMNS))


def store_rows(store_url: str, df: pd.DataFrame) -> pd.DataFrame:
    """grounding_rows of `df`'s shared-table episodes (the grounding scenario), their traces
    read inside the store's media roots (empty when it holds none)."""
    shared = df[df["task"].isin(SHARED_SCENE)]
    return grounding_rows(shared, url_roots(store_url))


def store_grounding(store_url: str, df: pd.DataFrame) -> pd.DataFrame:
    """grounding_table of `df`'s shared-table episodes (`store_rows`); empty when it holds
    none."""
    rows = store_rows(store_url, df)
    return grounding_table(rows) if len(rows) else pd.DataFrame()
