"""The scaling sweep's heatmap and convergence figures (export with `plotting.figure_bytes`)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.figure import Figure

from tap_core.scaling.table import has_intervals, metric_label, pivot, steps_label

MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "h")  # one per Stage 1 budget line


def _annotations(df: pd.DataFrame, grid: pd.DataFrame, metric: str, intervals: bool) -> np.ndarray:
    text = np.full(grid.shape, "", dtype=object)
    lo = pivot(df, metric, f"{metric}_lo") if intervals else None
    hi = pivot(df, metric, f"{metric}_hi") if intervals else None
    for i in range(grid.shape[0]):
        for j in range(grid.shape[1]):
            v = grid.iat[i, j]
            if np.isnan(v):
                continue
            text[i, j] = f"{v:.1f}"
            if intervals:
                text[i, j] += f"\n[{lo.iat[i, j]:.0f}, {hi.iat[i, j]:.0f}]"
    return text


def heatmap_figure(df: pd.DataFrame, metric: str = "avg_all", title: str = "") -> Figure:
    """Annotated heatmap of one metric: Stage 2 budget across, Stage 1 budget up.

    Cells of a sweep with Wilson bounds show `value [lo, hi]`."""
    grid = pivot(df, metric)
    intervals = has_intervals(df, metric)
    # few inches per cell: shown in a half-width column of a 1400 px window (about 450 px),
    # the cell numbers stay at least 11 px tall (tests/scaling)
    width = max(4.6, 1.6 + 0.36 * grid.shape[1])
    fig = Figure(figsize=(width, max(3.6, 1.2 + 0.42 * grid.shape[0])), layout="constrained")
    ax = fig.add_subplot()
    sns.heatmap(
        grid,
        ax=ax,
        annot=_annotations(df, grid, metric, intervals),
        fmt="",
        cmap="viridis",
        vmin=0.0,
        annot_kws={"fontsize": 8.5 if intervals else 10},
        cbar_kws={"label": f"{metric_label(metric)} success (%)"},
        linewidths=0.5,
    )
    ax.invert_yaxis()  # larger Stage 1 budgets at the top
    ax.set_xticklabels([steps_label(v) for v in grid.columns], rotation=0)
    ax.set_yticklabels([steps_label(v) if v else "0 (BC)" for v in grid.index], rotation=0)
    ax.set_xlabel("Stage 2 steps (behaviour cloning)")
    ax.set_ylabel("Stage 1 steps (inverse dynamics)")
    ax.set_title(title or f"{metric_label(metric)} by Stage 1 x Stage 2 budget")
    return fig


def convergence_figure(
    df: pd.DataFrame,
    metric: str = "avg_all",
    reference: float | None = None,
    reference_label: str = "Standard BC",
    title: str = "",
) -> Figure:
    """Success against Stage 2 steps, one line per Stage 1 budget.

    Standard BC is dashed: the sweep's own Stage 1 = 0 row if it has one, and/or a constant
    `reference` (the paper's main-table number). Wilson bounds, when present, are shaded."""
    grid = pivot(df, metric)
    intervals = has_intervals(df, metric)
    # sized like the heatmap: shown in a half-width column (about 450 px), its legend stays
    # at least 11 px tall (tests/scaling)
    fig = Figure(figsize=(5.0, 4.6), layout="constrained")
    ax = fig.add_subplot()
    pretrained = [s for s in grid.index if s > 0]
    # ordered budgets, light to dark, each with its own marker so neighbours tell apart
    colors = sns.color_palette("plasma_r", n_colors=max(len(pretrained), 1) + 1)[1:]
    for stage1, color, marker in zip(pretrained, colors, MARKERS * 3, strict=False):
        row = grid.loc[stage1].dropna()
        ax.plot(
            row.index,
            row.values,
            marker=marker,
            ms=5,
            lw=1.6,
            color=color,
            label=steps_label(stage1),
        )
        if intervals:
            lo = pivot(df, metric, f"{metric}_lo").loc[stage1, row.index]
            hi = pivot(df, metric, f"{metric}_hi").loc[stage1, row.index]
            ax.fill_between(row.index, lo.values, hi.values, color=color, alpha=0.12, lw=0)
    if 0 in grid.index:
        row = grid.loc[0].dropna()
        ax.plot(
            row.index,
            row.values,
            ls="--",
            color="black",
            marker="x",
            ms=4,
            label=f"{reference_label} (Stage 1 = 0)",
        )
        if intervals:
            lo = pivot(df, metric, f"{metric}_lo").loc[0, row.index]
            hi = pivot(df, metric, f"{metric}_hi").loc[0, row.index]
            ax.fill_between(row.index, lo.values, hi.values, color="black", alpha=0.08, lw=0)
    if reference is not None:
        ax.axhline(reference, ls="--", color="grey", label=f"{reference_label} ({reference:.2f}%)")
    ax.set_xlabel("Stage 2 steps (k)")
    ax.set_ylabel(f"{metric_label(metric)} success (%)")
    ax.set_title(title or f"Convergence of {metric_label(metric)} with Stage 2 training")
    ax.set_xticks(grid.columns.to_numpy(dtype=float))
    ax.set_xticklabels([steps_label(v) for v in grid.columns])
    ax.grid(alpha=0.3)
    # below the axes, where a narrow column does not cut it off
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", fontsize=10,
               ncols=min(4, len(ax.get_lines())), frameon=False, title="Stage 1 steps",
               title_fontsize=10)
    return fig
