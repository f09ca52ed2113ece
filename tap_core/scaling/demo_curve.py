"""The curve over demos: each arm's across-seed five-scenario average per real-world task
against demos per task, one point per exported seed run (its seeds.csv beside its seeds.json),
one series per Stage 1 recipe; as a figure, a Markdown table and sentences."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from tap_core.errors import AnalysisError
from tap_core.evaluation.tables import BC, TAP
from tap_core.plotting import percent_axes
from tap_core.scaling.arms import ARMS, leader
from tap_core.scaling.seed_files import FILE, RUN_FILE, per_seed, read_run, read_seeds

CURVE_COLUMNS = ("demos", "stage2_steps", "stage1", "task", "model", "seeds", "mean", "ci_low",
                 "ci_high", "per_seed", "trials")


def stage1_series(run: dict) -> str:
    """The recipe a run's points share on the curve (a `read_run` dict): its Stage 1's step
    count or R² rule, whether each seed trained its own, and whether the demos held the shared
    table's (--grounding)."""
    r2 = run["stage1_until_r2"]
    return ((f"Stage 1 {run['stage1_steps']:,} steps" if r2 is None else
             f"Stage 1 to R² {r2:g}") + ("" if run["shared_stage1"] else " per seed")
            + (", shared-table demos" if run["grounding"] else ""))


def demo_curve(runs: list[Path]) -> pd.DataFrame:
    """Every arm's five-scenario average per real-world task across seed runs that differ in
    demos per task or in their Stage 1 (`stage1_series`): each run's seeds.csv with its
    seeds.json's demos, steps and Stage 1 (CURVE_COLUMNS, sorted by task, model, Stage 1,
    demos). AnalysisError unless at least two runs with a valid seeds.json remain, no two at
    one demo count with one Stage 1."""
    parts, seen = [], {}
    for folder in runs:
        run = read_run(folder / RUN_FILE, f"{folder.name}/{RUN_FILE}")
        key = (run["real_world_demos"], stage1_series(run))
        if key in seen:
            raise AnalysisError(f"two seed runs at {key[0]} demos with {key[1]} ({seen[key]}, "
                                f"{folder.name}): keep one")
        seen[key] = folder.name
        df = read_seeds(folder / FILE, f"{folder.name}/{FILE}")
        df = df[(df["metric"] == "real_world_average") & df["model"].isin(list(ARMS))]
        parts.append(df.assign(demos=key[0], stage2_steps=run["stage2_steps"], stage1=key[1]))
    if len(parts) < 2:
        raise AnalysisError("a curve over demos needs at least two seed runs, each with its "
                            "seeds.json")
    return (pd.concat(parts)[list(CURVE_COLUMNS)]
            .sort_values(["task", "model", "stage1", "demos"]).reset_index(drop=True))


def _series(curve: pd.DataFrame) -> list[str]:
    """The curve's Stage 1 series, the one of most points first (then by name)."""
    counts = curve.groupby("stage1")["demos"].nunique()
    return sorted(counts.index, key=lambda name: (-counts[name], name))


SERIES_MARKERS = "osD^v"  # one marker per Stage 1 recipe on the curve


def _series_style(j: int) -> dict:
    """The line style of the curve's j-th Stage 1 series: the first solid and filled, the
    others dashed and hollow, each with its own marker."""
    return {"marker": SERIES_MARKERS[j % len(SERIES_MARKERS)], "ls": "-" if j == 0 else "--",
            "mfc": None if j == 0 else "none"}


def demo_curve_figure(curve: pd.DataFrame) -> Figure:
    """One panel per real-world task: each arm's across-seed five-scenario average against
    demos per task (log x axis, ticks at the runs' counts) with its hierarchical 95% interval
    as error bars and every seed's value as a dot. Colour is the arm; each further Stage 1
    recipe is dashed and hollow with a marker of its own. One legend below the panels names
    the arms and the recipes, so none covers the data."""
    tasks = list(dict.fromkeys(curve["task"]))
    demos = sorted(set(curve["demos"]))
    series = _series(curve)
    fig = Figure(figsize=(4.2 * len(tasks), 3.4 + 0.2 * len(series)), layout="constrained")
    for ax, task in zip(fig.subplots(1, len(tasks), squeeze=False)[0], tasks, strict=True):
        part = curve[curve["task"] == task]
        for j, name in enumerate(series):
            for i, (arm, label) in enumerate(ARMS.items()):
                rows = part[(part["model"] == arm) & (part["stage1"] == name)]
                if rows.empty:
                    continue
                # arms (and Stage 1 recipes) side by side on the log axis
                shift = 1 + 0.04 * (i - 1) + 0.13 * j
                x = rows["demos"].to_numpy() * shift
                ax.errorbar(x, rows["mean"], yerr=[rows["mean"] - rows["ci_low"],
                                                   rows["ci_high"] - rows["mean"]],
                            color=f"C{i}", capsize=3, lw=1.2, **_series_style(j),
                            label=label if len(series) == 1 else f"{label}, {name}")
                for xi, text in zip(x, rows["per_seed"], strict=True):
                    values = list(per_seed(text).values())
                    ax.scatter([xi] * len(values), values, color=f"C{i}", s=10, alpha=0.5,
                               zorder=3)
        ax.set_xscale("log")
        ax.set_xticks(demos, [str(d) for d in demos])
        ax.minorticks_off()
        percent_axes(ax, "demos per real-world task", "success %",
                     f"five-scenario average\n{task}")
    present = set(curve["model"])
    handles = [Line2D([], [], color=f"C{i}", marker="o", lw=1.2, label=label)
               for i, (arm, label) in enumerate(ARMS.items()) if arm in present]
    ncol = len(handles)  # one row of arms; with several recipes, the arms' column first
    if len(series) > 1:
        handles += [Line2D([], [], color="0.35", lw=1.2, label=name, **_series_style(j))
                    for j, name in enumerate(series)]
        ncol = -(-len(handles) // ncol)
    fig.legend(handles=handles, loc="outside lower center", fontsize=9, ncol=ncol,
               frameon=False)
    return fig


def curve_markdown(curve: pd.DataFrame) -> str:
    """The curve as a Markdown table: a row per real-world task and arm, a column per demo
    count (and Stage 1 recipe, where the runs have several), each cell the across-seed mean
    [95% interval] with every seed's value."""
    series = _series(curve)
    columns = sorted(set(zip(curve["demos"], curve["stage1"], strict=True)),
                     key=lambda c: (c[0], series.index(c[1])))
    steps = dict(zip(curve["demos"], curve["stage2_steps"], strict=True))
    head = [f"{d} demos ({steps[d]:,} steps" + (f", {s}" if len(series) > 1 else "") + ")"
            for d, s in columns]
    lines = ["| task | arm | " + " | ".join(head) + " |", "|---|---|" + "---|" * len(columns)]
    for (task, model), part in curve.groupby(["task", "model"], sort=False):
        cells = {(r["demos"], r["stage1"]): f"{r['mean']:.1f} [{r['ci_low']:.1f}, "
                 f"{r['ci_high']:.1f}] ("
                 + ", ".join(f"{v:.0f}" for v in per_seed(r["per_seed"]).values()) + ")"
                 for _, r in part.iterrows()}
        lines.append(f"| {task} | {ARMS[model]} | "
                     + " | ".join(cells.get(c, "–") for c in columns) + " |")
    return "\n".join(lines)


def describe_curve(curve: pd.DataFrame) -> list[str]:
    """Sentences: per task and demo count (and Stage 1 recipe, where the runs have several),
    each arm's mean [interval] over its seeds, and whether TAP's and BC's intervals part."""
    lines, several = [], curve["stage1"].nunique() > 1
    for (task, demos, stage1), part in curve.groupby(["task", "demos", "stage1"], sort=False):
        arms = {r["model"]: r for _, r in part.iterrows()}
        cells = [f"{ARMS[a]} {arms[a]['mean']:.1f}% [{arms[a]['ci_low']:.1f}, "
                 f"{arms[a]['ci_high']:.1f}]" for a in ARMS if a in arms]
        text = (f"{task}, {demos} demos" + (f", {stage1}" if several else "")
                + f" ({int(part['seeds'].min())}+ seeds): " + "; ".join(cells))
        if TAP in arms and BC in arms:
            ahead = leader(arms, TAP, BC)
            text += ("; TAP's and BC's intervals overlap" if ahead is None else
                     f"; TAP's and BC's intervals do not overlap: {ahead} is ahead")
        lines.append(text + ".")
    return lines


def regime_markdown(curve: pd.DataFrame) -> str:
    """The README's results table: a row per real-world task and arm, a column per demo count,
    each cell the across-seed mean [95% interval] and the number of training seeds, for the
    curve's main Stage 1 recipe (its series of most points; `curve_markdown` has them all)."""
    main = _series(curve)[0]
    part = curve[curve["stage1"] == main]
    demos = sorted(set(part["demos"]))
    steps = dict(zip(part["demos"], part["stage2_steps"], strict=True))
    lines = ["| task | arm | " + " | ".join(f"{d} demos" for d in demos) + " |",
             "|---|---|" + "---|" * len(demos)]
    for (task, model), rows in part.groupby(["task", "model"], sort=False):
        cells = {r["demos"]: f"{r['mean']:.1f} [{r['ci_low']:.1f}, {r['ci_high']:.1f}], "
                 f"{int(r['seeds'])} seeds" for _, r in rows.iterrows()}
        lines.append(f"| {task} | {ARMS[model]} | "
                     + " | ".join(cells.get(d, "–") for d in demos) + " |")
    lines.append("\n" + main + "; Stage 2 / BC steps " + " / ".join(
        f"{steps[d]:,}" for d in demos) + ".")
    return "\n".join(lines)
