"""Scaling analysis of a Stage 1 x Stage 2 sweep: the paper's appendix table or the project's own.

A sweep CSV has one row per (Stage 1 steps, Stage 2 steps) cell, both in thousands of steps
(`stage1_steps_k`, `stage2_steps_k`), success rates in percent per task (`<task>_partial`,
`<task>_entire`) and their averages (`avg_partial`, `avg_entire`, `avg_all`). The project's
own sweep adds trial counts (`trials_per_task`, `episodes`) and Wilson 95% bounds per metric
(`<metric>_lo`, `<metric>_hi`); a Stage 1 budget of 0 is Standard BC (no pretraining).

This module loads and validates such a file, pivots it to a grid and computes what the paper
argues in words (mean gradient along each axis, the best cell, whether Stage 2 behaviour
cloning saturates early, whether Stage 1 scale sets the ceiling).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np
import pandas as pd
from scipy.stats import spearmanr

from tap_core.errors import AnalysisError

STAGE1 = "stage1_steps_k"


STAGE2 = "stage2_steps_k"


KEY_COLUMNS = (STAGE1, STAGE2)


AVG_COLUMNS = ("avg_partial", "avg_entire", "avg_all")


TRIAL_COLUMNS = ("trials_per_task", "episodes")


INTERVAL_SUFFIXES = ("_lo", "_hi")


# The paper's SIMPLER tasks as its tables name them
PAPER_TASKS = ("spoon", "carrot", "blocks", "eggplant")


_AVG_LABELS = {"avg_partial": "Avg-P", "avg_entire": "Avg-E", "avg_all": "Avg-All"}


def metric_label(column: str) -> str:
    """Human label of a metric column, in the paper's words (Avg-All, Spoon Entire, ...)."""
    if column in _AVG_LABELS:
        return _AVG_LABELS[column]
    task, _, kind = column.rpartition("_")
    return f"{task.replace('_', ' ').title()} {kind.title()}"


def steps_label(steps_k: float) -> str:
    """Tick label of a budget in thousands of steps (20 -> '20k', 0.5 -> '0.5k')."""
    return f"{steps_k:g}k"


def task_prefixes(columns: list[str] | pd.Index) -> list[str]:
    """Task prefixes that have a `<task>_partial` or `<task>_entire` column, in column order."""
    prefixes: list[str] = []
    for col in columns:
        for kind in ("_partial", "_entire"):
            if col.endswith(kind) and col not in AVG_COLUMNS:
                prefix = col[: -len(kind)]
                if prefix not in prefixes:
                    prefixes.append(prefix)
    return prefixes


def metric_columns(df: pd.DataFrame) -> list[str]:
    """The selectable metric columns: each task's Partial and Entire, then the averages."""
    cols = [f"{t}_{kind}" for t in task_prefixes(df.columns) for kind in ("partial", "entire")]
    return cols + list(AVG_COLUMNS)


def has_intervals(df: pd.DataFrame, metric: str) -> bool:
    """Whether the sweep carries Wilson bounds for this metric (the project's own sweeps do)."""
    return all(f"{metric}{s}" in df.columns for s in INTERVAL_SUFFIXES)


def read_sweep(source: str | Path | bytes | IO, name: str | None = None) -> pd.DataFrame:
    """Read a sweep CSV (path, bytes or file object) and validate it; see `validate_sweep`."""
    label = name or (str(source) if isinstance(source, str | Path) else "uploaded file")
    if isinstance(source, bytes):
        source = io.BytesIO(source)
    try:
        raw = pd.read_csv(source, dtype=str, keep_default_na=False, skipinitialspace=True)
    except FileNotFoundError as err:
        raise AnalysisError(f"sweep {label}: file not found") from err
    except pd.errors.EmptyDataError as err:
        raise AnalysisError(f"sweep {label}: the file is empty; expected a CSV header") from err
    except (pd.errors.ParserError, UnicodeDecodeError) as err:
        raise AnalysisError(f"sweep {label}: not a readable CSV ({err})") from err
    raw.columns = [str(c).strip() for c in raw.columns]
    return validate_sweep(raw, name=label)


def _check_columns(df: pd.DataFrame, label: str) -> None:
    wanted = f"{STAGE1}, {STAGE2}, <task>_partial / <task>_entire pairs, " + ", ".join(AVG_COLUMNS)
    for col in (*KEY_COLUMNS, *AVG_COLUMNS):
        if col not in df.columns:
            raise AnalysisError(f"sweep {label}: column {col!r} is missing; a sweep needs {wanted}")
    tasks = task_prefixes(df.columns)
    if not tasks:
        raise AnalysisError(
            f"sweep {label}: no <task>_partial / <task>_entire columns; needs {wanted}"
        )
    for task in tasks:
        for kind in ("partial", "entire"):
            if f"{task}_{kind}" not in df.columns:
                raise AnalysisError(
                    f"sweep {label}: column '{task}_{kind}' is missing "
                    f"(task {task!r} has only one of its Partial / Entire columns)"
                )
    duplicated = df.columns[df.columns.duplicated()].tolist()
    if duplicated:
        raise AnalysisError(f"sweep {label}: column {duplicated[0]!r} appears more than once")


def _numeric_column(df: pd.DataFrame, col: str, label: str) -> pd.Series:
    values = pd.to_numeric(df[col].astype(str).str.strip(), errors="coerce")
    bad = values.isna() | ~np.isfinite(values.to_numpy(dtype=float, na_value=np.nan))
    if bad.any():
        row = int(np.flatnonzero(bad.to_numpy())[0])
        cell = df[col].iloc[row]
        raise AnalysisError(
            f"sweep {label}: data row {row + 1} (line {row + 2}), column {col!r} holds "
            f"{cell!r}, which is not a finite number"
        )
    return values.astype(float)


def _check_ranges(df: pd.DataFrame, percent_cols: list[str], label: str) -> None:
    checks = [(STAGE1, df[STAGE1] < 0, "a Stage 1 budget >= 0 (0 = Standard BC)")]
    checks.append((STAGE2, df[STAGE2] <= 0, "a Stage 2 budget > 0"))
    checks += [
        (c, (df[c] < 0) | (df[c] > 100), "a success rate in percent, 0..100") for c in percent_cols
    ]
    checks += [(c, df[c] < 0, "a count >= 0") for c in TRIAL_COLUMNS if c in df.columns]
    for col, bad, allowed in checks:
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            raise AnalysisError(
                f"sweep {label}: data row {row + 1} (line {row + 2}), column {col!r} is "
                f"{df[col].iloc[row]:g}; expected {allowed}"
            )


def _check_duplicates(df: pd.DataFrame, label: str) -> None:
    dup = df.duplicated(list(KEY_COLUMNS), keep=False)
    if dup.any():
        rows = np.flatnonzero(dup.to_numpy())
        first = df.iloc[rows[0]]
        same = [
            int(r) + 1
            for r in rows
            if df[STAGE1].iloc[r] == first[STAGE1] and df[STAGE2].iloc[r] == first[STAGE2]
        ]
        raise AnalysisError(
            f"sweep {label}: duplicate cell (stage1 {steps_label(first[STAGE1])}, stage2 "
            f"{steps_label(first[STAGE2])}) in data rows {', '.join(map(str, same))}; "
            "each (stage1_steps_k, stage2_steps_k) pair may appear once"
        )


def validate_sweep(df: pd.DataFrame, name: str = "sweep") -> pd.DataFrame:
    """Check a raw sweep table and return it numeric and sorted by (Stage 1, Stage 2).

    Raises AnalysisError naming the column (missing column), the row and column (non-numeric
    or out-of-range cell) or the repeated rows (duplicate cell). Other columns are kept as read.
    """
    if df.empty:
        raise AnalysisError(f"sweep {name}: the file has a header but no data rows")
    _check_columns(df, name)
    metrics = metric_columns(df)
    bounds = [f"{m}{s}" for m in metrics for s in INTERVAL_SUFFIXES if f"{m}{s}" in df.columns]
    trials = [c for c in TRIAL_COLUMNS if c in df.columns]
    out = df.copy()
    for col in (*KEY_COLUMNS, *metrics, *bounds, *trials):
        out[col] = _numeric_column(df, col, name)
    _check_ranges(out, metrics + bounds, name)
    _check_duplicates(out, name)
    return out.sort_values(list(KEY_COLUMNS)).reset_index(drop=True)


def load_reference(path: str | Path, model: str = "Standard BC") -> pd.Series:
    """One model's row of the paper's main SIMPLER table (e.g. Standard BC's 23.15 Avg-All)."""
    try:
        table = pd.read_csv(path)
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        raise AnalysisError(f"main results table {path}: cannot read it ({err})") from err
    if "model" not in table.columns:
        raise AnalysisError(f"main results table {path}: no 'model' column")
    rows = table[table["model"].astype(str).str.strip() == model]
    if rows.empty:
        known = ", ".join(table["model"].astype(str))
        raise AnalysisError(f"main results table {path}: no model {model!r}; it has {known}")
    return rows.iloc[0]


def pivot(df: pd.DataFrame, metric: str, column: str | None = None) -> pd.DataFrame:
    """Grid of one column: rows are Stage 1 budgets, columns Stage 2 budgets (NaN = no cell)."""
    if metric not in metric_columns(df):
        allowed = ", ".join(metric_columns(df))
        raise AnalysisError(f"unknown metric {metric!r}; this sweep has {allowed}")
    values = column or metric
    return df.pivot(index=STAGE1, columns=STAGE2, values=values).sort_index().sort_index(axis=1)


@dataclass
class ScalingConfig:
    """How the scaling summary reads a sweep."""

    metric: str = "avg_all"  # column summarised (any metric column of the sweep)
    saturation_fraction: float = 0.9  # a row has saturated once it reaches this share of its best
    early_fraction: float = 0.5  # "early" = within this first share of the Stage 2 range

    def __post_init__(self) -> None:
        if not 0.0 < self.saturation_fraction <= 1.0:
            raise AnalysisError(
                f"saturation_fraction must lie in (0, 1], got {self.saturation_fraction}"
            )
        if not 0.0 < self.early_fraction < 1.0:
            raise AnalysisError(f"early_fraction must lie in (0, 1), got {self.early_fraction}")


@dataclass
class ScalingSummary:
    """The numbers behind the paper's reading of its sweep, for one metric of one sweep."""

    metric: str
    stage1_gradient: float  # mean d(success)/d(Stage 1 steps), percentage points per 1k steps
    stage2_gradient: float  # mean d(success)/d(Stage 2 steps), percentage points per 1k steps
    stage2_late_gradient: float  # the same, over Stage 2 budgets past the early limit
    early_limit_k: float  # Stage 2 budget that ends "early" (early_fraction of the range)
    best_stage1_k: float
    best_stage2_k: float
    best_value: float
    rows: pd.DataFrame  # per Stage 1 budget: best value, where, and the saturation step
    median_saturation_k: float  # median over Stage 1 budgets of the Stage 2 saturation step
    saturates_early: bool
    ceiling_spearman: float  # rank correlation of Stage 1 budget with each row's best value
    cells: int
    saturation_fraction: float = 0.9
    pretrained_cells: int = 0  # cells with a Stage 1 budget > 0 (not Standard BC)
    cells_above_reference: int | None = None  # pretrained cells above `reference`
    reference: float | None = None


def mean_gradients(grid: pd.DataFrame) -> tuple[float, float]:
    """Mean partial derivative of the grid along Stage 1 and along Stage 2 (pp per 1k steps).

    Central differences inside the grid, one-sided at its edges (np.gradient on the real
    budget values, so uneven spacing is handled); empty cells are skipped. NaN for an axis
    with fewer than two budgets."""
    values = grid.to_numpy(dtype=float)
    s1 = grid.index.to_numpy(dtype=float)
    s2 = grid.columns.to_numpy(dtype=float)
    out = []
    for axis, coords in ((0, s1), (1, s2)):
        if len(coords) < 2:
            out.append(float("nan"))
            continue
        deriv = np.gradient(values, coords, axis=axis)
        out.append(float(np.nanmean(deriv)) if np.isfinite(deriv).any() else float("nan"))
    return out[0], out[1]


def saturation_table(grid: pd.DataFrame, fraction: float) -> pd.DataFrame:
    """Per Stage 1 budget: its best value, the Stage 2 budget of that best, and the first Stage 2
    budget reaching `fraction` of the best (NaN when the row never rises above 0)."""
    rows = []
    for stage1, row in grid.iterrows():
        row = row.dropna()
        if row.empty:
            continue
        best = float(row.max())
        reached = row[row >= fraction * best] if best > 0 else row.iloc[0:0]
        rows.append(
            {
                STAGE1: float(stage1),
                "best": best,
                "best_at_stage2_k": float(row.idxmax()),
                "saturation_stage2_k": float(reached.index[0]) if len(reached) else float("nan"),
            }
        )
    return pd.DataFrame(rows, columns=[STAGE1, "best", "best_at_stage2_k", "saturation_stage2_k"])


def summarize(
    df: pd.DataFrame, config: ScalingConfig | None = None, reference: float | None = None
) -> ScalingSummary:
    """What the paper says about its sweep in words, computed for this sweep and metric.

    `reference` (e.g. Standard BC's success in the paper's main table) adds how many cells
    beat it."""
    config = config or ScalingConfig()
    grid = pivot(df, config.metric)
    g1, g2 = mean_gradients(grid)
    best_idx = int(np.nanargmax(grid.to_numpy(dtype=float)))
    best_s1 = float(grid.index[best_idx // grid.shape[1]])
    best_s2 = float(grid.columns[best_idx % grid.shape[1]])
    rows = saturation_table(grid, config.saturation_fraction)
    sat = rows["saturation_stage2_k"].dropna()
    median_sat = float(sat.median()) if len(sat) else float("nan")
    s2 = grid.columns.to_numpy(dtype=float)
    early_limit = float(s2.min() + config.early_fraction * (s2.max() - s2.min()))
    late_gradient = float("nan")
    if len(s2) >= 2 and (s2 > early_limit).any():
        deriv = np.gradient(grid.to_numpy(dtype=float), s2, axis=1)[:, s2 > early_limit]
        late_gradient = float(np.nanmean(deriv)) if np.isfinite(deriv).any() else float("nan")
    ceiling = float("nan")
    if len(rows) >= 3 and rows["best"].nunique() > 1:
        ceiling = float(spearmanr(rows[STAGE1], rows["best"]).statistic)
    pretrained = df.loc[df[STAGE1] > 0, config.metric].to_numpy(dtype=float)
    above = None if reference is None else int((pretrained > reference).sum())
    return ScalingSummary(
        metric=config.metric,
        stage1_gradient=g1,
        stage2_gradient=g2,
        stage2_late_gradient=late_gradient,
        early_limit_k=early_limit,
        best_stage1_k=best_s1,
        best_stage2_k=best_s2,
        best_value=float(grid.loc[best_s1, best_s2]),
        rows=rows,
        median_saturation_k=median_sat,
        saturates_early=bool(len(sat) and median_sat <= early_limit and len(s2) > 1),
        ceiling_spearman=ceiling,
        cells=int(np.isfinite(grid.to_numpy(dtype=float)).sum()),
        saturation_fraction=config.saturation_fraction,
        pretrained_cells=len(pretrained),
        cells_above_reference=above,
        reference=reference,
    )


def _fmt(x: float, spec: str = ".3f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def _moves(gradient: float) -> str:
    """The verb a gradient's sign gives (the sentences say which way, not only how much)."""
    return "raise" if gradient > 1e-9 else "lower" if gradient < -1e-9 else "do not change"


def describe(summary: ScalingSummary, reference_label: str = "Standard BC") -> list[str]:
    """The summary as sentences (markdown), in the order the paper makes its argument."""
    label = metric_label(summary.metric)
    g1, g2 = summary.stage1_gradient, summary.stage2_gradient
    if math.isnan(g1) or math.isnan(g2):
        verdict = "cannot compare the two axes (an axis has a single budget)"
    elif max(abs(g1), abs(g2)) < 1e-9:
        verdict = "neither budget changes it"
    elif min(abs(g1), abs(g2)) < 1e-9:
        verdict = f"only the Stage {1 if abs(g1) > abs(g2) else 2} budget changes it"
    else:
        k, ratio = (1, abs(g1) / abs(g2)) if abs(g1) > abs(g2) else (2, abs(g2) / abs(g1))
        verdict = f"the Stage {k} budget moves it more ({ratio:.1f}x)"
    if not (math.isnan(g1) or math.isnan(g2)):
        verdict += (f"; on average more Stage 1 steps {_moves(g1)} it and more Stage 2 steps "
                    f"{_moves(g2)} it")
    bc = summary.rows[summary.rows[STAGE1] == 0]
    bc_sat = float(bc["saturation_stage2_k"].iloc[0]) if len(bc) else float("nan")
    early = f"the early {summary.early_limit_k:g}k"
    bc_text = ("" if math.isnan(bc_sat) else
               f"; the Standard BC row (Stage 1 = 0) by Stage 2 {steps_label(bc_sat)}, "
               f"{'within' if bc_sat <= summary.early_limit_k else 'past'} {early}")
    lines = [
        f"**Mean gradient** of {label}: {_fmt(g1)} pp per 1k Stage 1 steps, {_fmt(g2)} pp per "
        f"1k Stage 2 steps: {verdict}.",
        f"**Best cell**: {summary.best_value:.2f}% at Stage 1 {steps_label(summary.best_stage1_k)}"
        f", Stage 2 {steps_label(summary.best_stage2_k)} (of {summary.cells} cells).",
        f"**Stage 2 saturation**: the median Stage 1 row reaches its plateau (first cell within "
        f"{summary.saturation_fraction:.0%} of its best) by Stage 2 "
        + (
            "n/a (no row rises above 0)"
            if math.isnan(summary.median_saturation_k)
            else steps_label(summary.median_saturation_k)
        )
        + (f", within {early}" if summary.saturates_early else f", past {early}")
        + bc_text
        + f"; past Stage 2 {summary.early_limit_k:g}k the Stage 2 gradient is "
        f"{_fmt(summary.stage2_late_gradient)} pp per 1k steps.",
        f"**Ceiling vs Stage 1**: rank correlation of Stage 1 budget with each row's best "
        f"{label} is "
        + (
            f"{summary.ceiling_spearman:.2f}."
            if not math.isnan(summary.ceiling_spearman)
            else "n/a (needs 3 or more Stage 1 budgets whose bests differ)."
        ),
    ]
    if summary.reference is not None:
        lines.append(
            f"**Against {reference_label}** ({summary.reference:.2f}%): "
            f"{summary.cells_above_reference} of {summary.pretrained_cells} pretrained cells "
            "(Stage 1 > 0) are above it."
        )
    return lines


SWEEPS_DIR = "sweeps"  # workspace sub-folder holding the project's own sweep CSVs


def find_sweeps(root: Path) -> list[Path]:
    """The project's own sweep CSVs in a workspace (`<root>/sweeps/*.csv`), sorted by name."""
    folder = Path(root) / SWEEPS_DIR
    return sorted(folder.glob("*.csv")) if folder.is_dir() else []


def own_reference(df: pd.DataFrame, metric: str) -> tuple[float, float] | None:
    """A sweep's own Standard BC (its Stage 1 = 0 row) at its largest Stage 2 budget, as
    (value, stage2_k); None when the sweep has no zero row."""
    bc = df[df[STAGE1] == 0]
    if bc.empty:
        return None
    last = bc.loc[bc[STAGE2].idxmax()]
    return float(last[metric]), float(last[STAGE2])
