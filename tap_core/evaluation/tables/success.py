"""Success tables from stored rows: Wilson intervals, success rates per group, the paper's
SIMPLER and real-world layouts, the per-scenario table of the Perturbation page and the text
`tap evaluate` prints."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
from statsmodels.stats.proportion import proportion_confint

from tap_core.evaluation.grids import sweep_point
from tap_core.evaluation.protocol import PAPER_SCENARIOS, REAL_WORLD_TASKS, SIMPLER_TASKS
from tap_core.evaluation.tables.splits import one_split, select_split
from tap_core.evaluation.tables.train_seeds import has_train_seeds, paired_tables, seed_summary


def wilson(successes: int, trials: int) -> tuple[float, float]:
    """Wilson 95% interval of a success rate, in percent."""
    if trials == 0:
        return (float("nan"), float("nan"))
    low, high = proportion_confint(successes, trials, alpha=0.05, method="wilson")
    return 100 * low, 100 * high


def rate_table(df: pd.DataFrame, by: list[str], column: str = "success",
               split: str | None = None) -> pd.DataFrame:
    """Success rate (percent) with Wilson 95% interval and counts per group (of one split,
    unless grouped by "split")."""
    df = select_split(df, split)
    if "split" not in by:
        one_split(df)
    rows = []
    for key, group in df.groupby(by, sort=False):
        k, n = int(group[column].sum()), len(group)
        low, high = wilson(k, n)
        rows.append({**dict(zip(by, key if isinstance(key, tuple) else (key,), strict=True)),
                     "rate": 100 * k / n, "ci_low": low, "ci_high": high, "successes": k,
                     "trials": n})
    return pd.DataFrame(rows, columns=[*by, "rate", "ci_low", "ci_high", "successes", "trials"])


def simpler_table(df: pd.DataFrame, split: str | None = None) -> pd.DataFrame:
    """The paper's SIMPLER layout: per task Partial / Entire, then Avg-P, Avg-E, Avg-All."""
    df = select_split(df, split)
    one_split(df)
    df = df[df["task"].isin(SIMPLER_TASKS) & (df["scenario"] == "standard")]
    rows = []
    for model, group in df.groupby("model", sort=False):
        row: dict[str, Any] = {"model": model}
        parts, entires = [], []
        for task in SIMPLER_TASKS:
            g = group[group["task"] == task]
            if g.empty:
                continue
            short = _SHORT[task]
            row[f"{short}_partial"] = 100 * g["partial"].mean()
            row[f"{short}_entire"] = 100 * g["success"].mean()
            parts.append(row[f"{short}_partial"])
            entires.append(row[f"{short}_entire"])
        if parts:
            row["avg_partial"] = float(np.mean(parts))
            row["avg_entire"] = float(np.mean(entires))
            row["avg_all"] = float(np.mean(parts + entires))
            row["trials_per_task"] = int(group.groupby("task").size().min())
        rows.append(row)
    return pd.DataFrame(rows) if rows else pd.DataFrame(columns=["model"])


def real_world_table(df: pd.DataFrame, split: str | None = None) -> pd.DataFrame:
    """The paper's real-world layout: success per task and scenario with Wilson intervals."""
    df = select_split(df, split)
    return rate_table(df[df["task"].isin(REAL_WORLD_TASKS)], ["task", "scenario", "model"])


_SHORT = {"put_spoon_on_towel": "spoon", "put_carrot_on_plate": "carrot",
          "stack_green_on_yellow": "blocks", "put_eggplant_in_basket": "eggplant"}


def format_tables(df: pd.DataFrame, split: str | None = None) -> str:
    """Both tables as text for the CLI."""
    df = select_split(df, split)
    parts = []
    sim = simpler_table(df)
    if not sim.empty and "avg_all" in sim:
        parts.append("SIMPLER layout (percent):\n" + sim.round(1).to_string(index=False))
    real = real_world_table(df)
    if not real.empty:
        real = real.assign(interval=[f"[{lo:.0f}, {hi:.0f}]" for lo, hi in
                                     zip(real.ci_low, real.ci_high, strict=True)])
        parts.append("Real-world layout (success %, Wilson 95%):\n" + real[
            ["task", "scenario", "model", "rate", "interval", "trials"]].round(1).to_string(
            index=False))
    other = rate_table(df, ["task", "scenario", "model"]) if not parts else None
    if other is not None and not other.empty:
        parts.append(other.round(1).to_string(index=False))
    if has_train_seeds(df):
        summary = seed_summary(df)
        if not summary.empty:
            parts.append("Across training seeds (mean success %, 95% over seeds, then trials):\n"
                         + summary.drop(columns="trials").round(1).to_string(index=False))
        paired = paired_tables(df)
        if not paired.empty:
            parts.append("Arms paired, McNemar on the same test episodes:\n"
                         + paired.round(4).to_string(index=False))
    return "\n\n".join(parts)


def _scenario_key(scenario: str, order: dict[str, int]) -> tuple:
    """Protocol scenarios in protocol order, then sweep points by dimension and by their
    strength as a number (-30 before -20), then any other name."""
    point = sweep_point(scenario)
    if scenario in order or point is None:
        return (order.get(scenario, len(order) + 1), "", 0.0, scenario)
    return (len(order), point[0], float(point[1]), scenario)


def scenario_table(df: pd.DataFrame, column: str = "success",
                   split: str | None = None) -> pd.DataFrame:
    """The paper's real-world layout: rows (task, scenario) in protocol order plus an average
    row per task, a column per model with 'rate [Wilson low, high] (n)'."""
    if df is None or not len(df):
        return pd.DataFrame()
    table = rate_table(df, ["task", "scenario", "model"], column, split)
    if table.empty:
        return pd.DataFrame()
    order = {s: i for i, s in enumerate(PAPER_SCENARIOS)}
    table["cell"] = [f"{r:.0f} [{lo:.0f}, {hi:.0f}] (n={n})" for r, lo, hi, n in
                     zip(table.rate, table.ci_low, table.ci_high, table.trials, strict=True)]
    wide = table.pivot(index=["task", "scenario"], columns="model", values="cell")
    means = table.groupby(["task", "model"])["rate"].mean().unstack("model")
    rows = []
    for task in dict.fromkeys(table["task"]):
        part = wide.loc[task]
        part = part.loc[sorted(part.index, key=lambda s: _scenario_key(s, order))]
        rows += [{"task": task, "scenario": s, **part.loc[s].to_dict()} for s in part.index]
        rows.append({"task": task, "scenario": "average",
                     **{m: f"{v:.0f}" for m, v in means.loc[task].items()}})
    return pd.DataFrame(rows)


def partial_table(df: pd.DataFrame) -> pd.DataFrame:
    """Partial success (the grasp) per scenario and model, %: scenario, model, partial."""
    if df is None or not len(df):
        return pd.DataFrame(columns=["scenario", "model", "partial"])
    rate = df.groupby(["scenario", "model"], sort=False)["partial"].mean() * 100
    return rate.round(1).reset_index()
