"""The data-efficiency comparison: TAP Stage 2 and Standard BC trained on K demos per real-world
task (`tap experiment --compare data_efficiency`), on the real-world protocol's test seeds.

`experiment.data_efficiency` writes one row per (demos, model, task, scenario) with the success
rate (`mean`, a fraction) and the trial count; this module reads that CSV, checks it, turns it
into percent with Wilson 95% intervals (per scenario and pooled over the scenarios) and draws
success against demos."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from tap_core.errors import AnalysisError
from tap_core.evaluation.tables import checked_csv, wilson
from tap_core.plotting import percent_axes

COMPARISONS_DIR = "comparisons"  # workspace sub-folder of the experiment's comparison tables
FILE = "data_efficiency.csv"
COLUMNS = ("demos", "model", "task", "scenario", "mean", "count")
ALL_SCENARIOS = "five-scenario mean"  # the `scenario` of rows pooled over every scenario
MODEL_LABELS = {"tap_stage2": "TAP (Stage 2)", "standard_bc": "Standard BC"}


def read_data_efficiency(source: Path | str | bytes, name: str = "data efficiency") -> pd.DataFrame:
    """The comparison's CSV (a path or its bytes), checked: its columns and numbers, demos > 0,
    rates in [0, 1], counts >= 1, and the same scenarios for every (demos, model, task)."""
    df = checked_csv(source, COLUMNS, ("demos", "mean", "count"), name)
    if (df["demos"] <= 0).any() or (df["count"] < 1).any():
        raise AnalysisError(f"{name}: demos must be > 0 and count >= 1 in every row")
    if not df["mean"].between(0, 1).all():
        raise AnalysisError(f"{name}: mean is a success fraction in [0, 1]")
    scenarios = df.groupby(["demos", "model", "task"])["scenario"].apply(frozenset)
    if scenarios.nunique() > 1:
        raise AnalysisError(f"{name}: every (demos, model, task) needs the same scenarios; "
                            f"found {sorted(sorted(s) for s in set(scenarios))}")
    return df.astype({"demos": int, "count": int})


def percent_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per (demos, model, task, scenario): success % with its Wilson 95% interval and trials,
    plus each (demos, model, task)'s pooled row with scenario ALL_SCENARIOS (its trials
    pooled, so the interval counts each episode once)."""
    df = df.assign(successes=(df["mean"] * df["count"]).round().astype(int))
    pooled = (df.groupby(["demos", "model", "task"], as_index=False)[["successes", "count"]]
              .sum().assign(scenario=ALL_SCENARIOS))
    rows = pd.concat([df[["demos", "model", "task", "scenario", "successes", "count"]], pooled])
    bounds = [wilson(s, n) for s, n in zip(rows["successes"], rows["count"], strict=True)]
    rows = rows.assign(success=100 * rows["successes"] / rows["count"],
                       lo=[b[0] for b in bounds], hi=[b[1] for b in bounds])
    return rows.sort_values(["task", "scenario", "model", "demos"]).reset_index(drop=True)


def data_efficiency_figure(df: pd.DataFrame) -> Figure:
    """Success % against demos per task (log x axis), one line per model and scenario view
    (standard solid, five-scenario mean dashed), Wilson 95% bands."""
    table = percent_table(df)
    tasks = sorted(table["task"].unique())
    fig = Figure(figsize=(4.2 * len(tasks), 3.6), layout="constrained")
    axes = fig.subplots(1, len(tasks), squeeze=False)[0]
    styles = {"standard": "-", ALL_SCENARIOS: "--"}
    colours = dict(zip(sorted(table["model"].unique()), ("C0", "C1", "C2", "C3", "C4"),
                       strict=False))
    for ax, task in zip(axes, tasks, strict=True):
        for (model, scenario), rows in table[table["task"] == task].groupby(["model", "scenario"]):
            if scenario not in styles:
                continue
            x = rows["demos"].to_numpy()
            ax.plot(x, rows["success"], styles[scenario], marker="o", color=colours[model],
                    label=f"{MODEL_LABELS.get(model, model)}, {scenario}")
            ax.fill_between(x, rows["lo"], rows["hi"], color=colours[model], alpha=0.12)
        demos = np.sort(table["demos"].unique())
        ax.set_xscale("log", base=2)
        ax.set_xticks(demos, [str(d) for d in demos])
        percent_axes(ax, "expert demos per real-world task", "success % (Wilson 95%)", task)
    axes[0].legend(fontsize=9, loc="best")
    return fig


def describe(df: pd.DataFrame) -> list[str]:
    """The comparison in words, computed: per task and view, where TAP is above BC (their
    intervals apart or not)."""
    table = percent_table(df)
    lines = []
    for (task, scenario), rows in table.groupby(["task", "scenario"]):
        wide = rows.pivot(index="demos", columns="model", values=["success", "lo", "hi"])
        if not {"tap_stage2", "standard_bc"} <= set(wide["success"].columns):
            continue
        tap, bc = wide["success"]["tap_stage2"], wide["success"]["standard_bc"]
        apart = (wide["lo"]["tap_stage2"] > wide["hi"]["standard_bc"]) | (
            wide["hi"]["tap_stage2"] < wide["lo"]["standard_bc"])
        cells = ", ".join(f"{d}: {t:.0f} vs {b:.0f}{' (apart)' if a else ''}"
                          for d, t, b, a in zip(wide.index, tap, bc, apart, strict=True))
        lines.append(f"{task}, {scenario}: TAP above BC at {int((tap > bc).sum())} of "
                     f"{len(tap)} demo counts; TAP vs BC % by demos: {cells}")
    return lines
