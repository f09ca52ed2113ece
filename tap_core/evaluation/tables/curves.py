"""Robustness curves over a perturbation sweep: success with its Wilson interval per strength,
their checked CSV and their figure (a panel per dimension and task)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from tap_core.errors import AnalysisError, ConfigError
from tap_core.evaluation.grids import sweep_point
from tap_core.evaluation.tables.splits import select_split
from tap_core.evaluation.tables.success import rate_table


def robustness_curve(df: pd.DataFrame, column: str = "success",
                     split: str | None = None) -> pd.DataFrame:
    """Success (percent) with Wilson 95% interval per (dimension, strength, task, model)."""
    cols = list(CURVE_COLUMNS)
    if df is None or not len(df):
        return pd.DataFrame(columns=cols)
    df = select_split(df, split)
    points = [sweep_point(s) for s in df["scenario"]]
    keep = np.array([p is not None for p in points])
    if not keep.any():
        return pd.DataFrame(columns=cols)
    part = df[keep].assign(dimension=[p[0] for p in points if p],
                           strength=[p[1] for p in points if p])
    table = rate_table(part, ["dimension", "strength", "task", "model"], column)
    return table.sort_values(["dimension", "task", "model", "strength"]).reset_index(drop=True)[
        cols]


CURVE_COLUMNS = ("dimension", "strength", "task", "model", "rate", "ci_low", "ci_high",
                 "successes", "trials")


def checked_csv(source: Path | str | bytes, columns: tuple[str, ...], numbers: tuple[str, ...],
                name: str) -> pd.DataFrame:
    """A CSV (a path or its bytes) with `columns` (in that order), refused by name when it
    cannot be read, lacks a column, has no rows, or has a non-number or a gap in `numbers`."""
    try:
        df = pd.read_csv(io.BytesIO(source) if isinstance(source, bytes) else source)
    except (OSError, ValueError, pd.errors.ParserError) as err:
        raise AnalysisError(f"{name}: cannot read the CSV ({err})") from err
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise AnalysisError(f"{name}: missing column(s) {missing}; it has {list(df.columns)}")
    if df.empty:
        raise AnalysisError(f"{name}: no rows")
    for col in numbers:
        if not pd.api.types.is_numeric_dtype(df[col]) or df[col].isna().any():
            raise AnalysisError(f"{name}: column {col!r} must be numbers, with none missing")
    return df[list(columns)]


def read_curve(path: Path) -> pd.DataFrame:
    """A robustness curve saved as CSV (robustness_curve's columns), checked."""
    numbers = ("strength", "rate", "ci_low", "ci_high", "successes", "trials")
    curve = checked_csv(path, CURVE_COLUMNS, numbers, str(path))
    if not curve[["rate", "ci_low", "ci_high"]].stack().between(0, 100).all():
        raise AnalysisError(f"{path}: rate and its bounds are percentages in [0, 100]")
    inverted = curve[(curve["ci_low"] > curve["rate"]) | (curve["rate"] > curve["ci_high"])]
    if len(inverted):
        row = inverted.index[0] + 2  # as a spreadsheet numbers it (header 1)
        raise AnalysisError(f"{path}, row {row}: ci_low <= rate <= ci_high does not hold")
    bad = curve[(curve["trials"] < 1) | (curve["successes"] < 0)
                | (curve["successes"] > curve["trials"])]
    if len(bad):
        raise AnalysisError(f"{path}, row {bad.index[0] + 2}: successes must lie in "
                            "[0, trials] and trials be at least 1")
    return curve


def curve_figure(curve: pd.DataFrame, title: str = "") -> Figure:
    """One panel per (dimension, task): a line per model with its Wilson 95% band."""
    import seaborn as sns  # heavy: seaborn

    if curve.empty:
        raise ConfigError("no sweep results to plot: run a grid sweep first")
    panels = list(dict.fromkeys(zip(curve["dimension"], curve["task"], strict=True)))
    models = list(dict.fromkeys(curve["model"]))
    colours = dict(zip(models, sns.color_palette("colorblind", len(models)), strict=True))
    fig = Figure(figsize=(4.2 * len(panels), 3.2), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (dim, task) in zip(axes, panels, strict=True):
        sub = curve[(curve["dimension"] == dim) & (curve["task"] == task)]
        for model in models:
            m = sub[sub["model"] == model].sort_values("strength")
            if m.empty:
                continue
            n = int(m["trials"].min())
            ax.plot(m["strength"], m["rate"], marker="o", color=colours[model],
                    label=f"{model} (n={n}/point)")
            ax.fill_between(m["strength"], m["ci_low"], m["ci_high"], color=colours[model],
                            alpha=0.18, lw=0)
        ax.set_xlabel(dim)
        ax.set_ylabel("success (entire), %")
        ax.set_ylim(-3, 103)
        ax.set_title(task, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig
