"""The Stage 1 scale comparison: TAP with Stage 1 on shares of the task-agnostic episodes
(`tap experiment --compare stage1_scale`), beside the paper's TAP-8k / 14k / 20k rows.

`experiment.stage1_scale` writes the paper's SIMPLER layout with a row per Stage 1 share (BC as
share 0: no Stage 1), test seeds. This module reads that CSV, checks it, adds Wilson 95%
intervals for Avg-Partial and Avg-Entire (each task's trials pooled: the four tasks have the
same trial count, so the pooled rate is the average), draws success against Stage 1 episodes
and says whether it rises with them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from tap_core.errors import AnalysisError
from tap_core.evaluation.tables import checked_csv, wilson
from tap_core.plotting import percent_axes

FILE = "stage1_scale.csv"
TASKS = ("spoon", "carrot", "blocks", "eggplant")  # the paper's SIMPLER columns
RATES = tuple(f"{t}_{kind}" for t in TASKS for kind in ("partial", "entire"))
AVERAGES = ("avg_partial", "avg_entire", "avg_all")
COLUMNS = ("model", "stage1_share", "stage1_episodes", *RATES, *AVERAGES, "trials_per_task")
PAPER_ROWS = {"Standard BC": 0, "TAP-8k episodes": 8000, "TAP-14k episodes": 14000,
              "TAP-20k episodes": 20000}  # the paper's main table, by Stage 1 episodes


def read_stage1_scale(source: Path | str | bytes, name: str = "Stage 1 scale") -> pd.DataFrame:
    """The comparison's CSV (a path or its bytes), checked: columns, numbers, shares in [0, 1],
    rates in [0, 100], trials >= 1, one row per share. Sorted by share."""
    df = checked_csv(source, COLUMNS, COLUMNS[1:], name)
    if not df["stage1_share"].between(0, 1).all() or (df["stage1_episodes"] < 0).any():
        raise AnalysisError(f"{name}: stage1_share must be in [0, 1], episodes >= 0")
    if not df[list(RATES + AVERAGES)].stack().between(0, 100).all():
        raise AnalysisError(f"{name}: success columns are percentages in [0, 100]")
    if (df["trials_per_task"] < 1).any():
        raise AnalysisError(f"{name}: trials_per_task must be >= 1")
    if df["stage1_share"].duplicated().any():
        raise AnalysisError(f"{name}: one row per Stage 1 share; "
                            f"{sorted(df['stage1_share'][df['stage1_share'].duplicated()])} "
                            "repeat")
    return df.sort_values("stage1_share").reset_index(drop=True)


def with_intervals(df: pd.DataFrame) -> pd.DataFrame:
    """Adds <avg>_lo / <avg>_hi (Wilson 95%) for avg_partial and avg_entire: each task's
    successes (rate x trials) pooled over the four tasks."""
    out = df.copy()
    for kind in ("partial", "entire"):
        successes = sum((df[f"{t}_{kind}"] / 100 * df["trials_per_task"]).round() for t in TASKS)
        bounds = [wilson(int(s), int(4 * n)) for s, n in
                  zip(successes, df["trials_per_task"], strict=True)]
        out[f"avg_{kind}_lo"] = [b[0] for b in bounds]
        out[f"avg_{kind}_hi"] = [b[1] for b in bounds]
    return out


def paper_rows(main_table: pd.DataFrame) -> pd.DataFrame:
    """The paper's Standard BC and TAP-8k / 14k / 20k rows with their Stage 1 episodes."""
    rows = main_table[main_table["model"].isin(PAPER_ROWS)].copy()
    rows["stage1_episodes"] = rows["model"].map(PAPER_ROWS)
    return rows.sort_values("stage1_episodes").reset_index(drop=True)


def stage1_scale_figure(df: pd.DataFrame, paper: pd.DataFrame | None = None) -> Figure:
    """Avg-Partial, Avg-Entire (Wilson 95% bands) and Avg-All against Stage 1 episodes, the
    own comparison on the left, the paper's main-table rows on the right."""
    panels = [("own (test seeds)", with_intervals(df))]
    if paper is not None and not paper.empty:
        panels.append(("paper (SIMPLER WidowX)", paper))
    fig = Figure(figsize=(4.6 * len(panels), 3.6), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    labels = {"avg_partial": "Avg-Partial", "avg_entire": "Avg-Entire", "avg_all": "Avg-All"}
    for ax, (title, rows) in zip(axes, panels, strict=True):
        x = rows["stage1_episodes"].to_numpy(dtype=float)
        for colour, col in zip(("C0", "C1", "C2"), AVERAGES, strict=True):
            ax.plot(x, rows[col], "-o", color=colour, label=labels[col])
            if f"{col}_lo" in rows:
                ax.fill_between(x, rows[f"{col}_lo"], rows[f"{col}_hi"], color=colour, alpha=0.12)
        ax.set_xticks(x, [f"{v:g}" for v in x])
        percent_axes(ax, "Stage 1 episodes (0: Standard BC, no Stage 1)", "success %", title,
                     top=max(60.0, float(np.nanmax(rows[list(AVERAGES)].to_numpy())) + 5))
    axes[0].legend(fontsize=9, loc="best")
    return fig


def describe(df: pd.DataFrame, paper: pd.DataFrame | None = None) -> list[str]:
    """The comparison in words, computed: for each average, its values by share, whether it
    rises with every step in Stage 1 data, and (with `paper`) the paper's."""
    tap = df[df["stage1_share"] > 0]
    lines = []
    for col, label in zip(AVERAGES, ("Avg-Partial", "Avg-Entire", "Avg-All"), strict=True):
        values = tap[col].to_numpy()
        rising = bool(np.all(np.diff(values) > 0))
        cells = ", ".join(f"{e:g} episodes: {v:.1f}"
                          for e, v in zip(tap["stage1_episodes"], values, strict=True))
        trend = "rises" if rising else "does not rise"
        line = f"{label}: {cells}; {trend} with every step in Stage 1 data"
        bc = df[df["stage1_share"] == 0]
        if not bc.empty:
            line += f" (Standard BC, no Stage 1: {float(bc[col].iloc[0]):.1f})"
        if paper is not None and col in paper:
            theirs = paper[paper["stage1_episodes"] > 0][col].to_numpy()
            line += f"; the paper's TAP-8k / 14k / 20k: {' / '.join(f'{v:.1f}' for v in theirs)}"
        lines.append(line)
    return lines
