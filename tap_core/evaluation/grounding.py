"""Instruction grounding: does a policy go for the object its instruction names?

Read from a rollout's trace, so every stored evaluation episode can be scored again:

- **first move**: the direction of the end-effector's first move in the table plane (from its
  start to where it first lies `FIRST_MOVE_M` away) against the direction from its start to
  each object on the table; the object within the smallest angle is where it first went;
- **lowest point**: the object nearest (in the table plane) the end-effector where it was
  lowest, which for a pick is where it grasped or tried to.

The named object is the trace's `target` role (the task's source). The grounding scenario
puts every object of `SHARED_SCENE_TASKS` on one table (the `shared_<task>` tasks), so that
the scene no longer tells the task and only the instruction can: the score there is the share
of episodes whose first move and lowest point are nearest the named object. Distractors are
left out of the candidates; they are never named.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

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
    `roots`: model, task, scenario, seed, success, the named object, where the first move and
    the lowest point went, and whether each is the named one."""
    from tap_core.data.trace import load_trace
    from tap_core.evaluation.replay import stored_file

    rows = []
    for ep in df.to_dict(orient="records"):
        path = stored_file(ep.get("trace"), roots)
        if path is None:
            continue
        g = grounding_of(load_trace(path))
        rows.append({k: ep.get(k) for k in ("model", "task", "scenario", "seed", "success")}
                    | g | {"first_move_named": g["first_move"] == g["named"],
                           "lowest_named": g["lowest"] == g["named"]})
    return pd.DataFrame(rows, columns=["model", "task", "scenario", "seed", "success", "named",
                                       "first_move", "lowest", "first_move_named",
                                       "lowest_named"])


def grounding_table(rows: pd.DataFrame) -> pd.DataFrame:
    """Per model and task (and both tasks together, task "all"): episodes, and the percentage
    of first moves, of lowest points and of successes on the named object, each with its
    Wilson 95% interval."""
    from tap_core.evaluation.tables import wilson

    out = []
    for (model, task), g in pd.concat([rows, rows.assign(task="all")]).groupby(
            ["model", "task"], sort=True):
        row = {"model": model, "task": task, "episodes": len(g)}
        for col, name in (("first_move_named", "first_move"), ("lowest_named", "lowest"),
                          ("success", "success")):
            k = int(g[col].astype(bool).sum())
            low, high = wilson(k, len(g))
            row |= {f"{name}_pct": round(100 * k / len(g), 1), f"{name}_low": round(low, 1),
                    f"{name}_high": round(high, 1)}
        out.append(row)
    return pd.DataFrame(out)


def grounding_markdown(table: pd.DataFrame) -> str:
    """The grounding table as Markdown: per model and task, each share with its interval."""
    if table.empty:
        return ""

    def cell(r, name):
        return (f"{getattr(r, name + '_pct'):.0f}% [{getattr(r, name + '_low'):.0f}, "
                f"{getattr(r, name + '_high'):.0f}]")

    lines = ["| model | task | episodes | first move on the named object | lowest point on it "
             "| success |", "|---|---|---|---|---|---|"]
    lines += [f"| {r.model} | {r.task} | {r.episodes} | {cell(r, 'first_move')} | "
              f"{cell(r, 'lowest')} | {cell(r, 'success')} |" for r in table.itertuples()]
    return "\n".join(lines)


def store_grounding(store_url: str, df: pd.DataFrame) -> pd.DataFrame:
    """grounding_table of `df`'s shared-table episodes (the grounding scenario), their traces
    read inside the store's media roots; empty when it holds none."""
    from tap_core.failures.queue import url_roots
    from tap_core.sim import SHARED_SCENE

    shared = df[df["task"].isin(SHARED_SCENE)]
    if shared.empty:
        return pd.DataFrame()
    return grounding_table(grounding_rows(shared, url_roots(store_url)))
