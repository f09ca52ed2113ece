"""The training-seed comparison: each arm of `tap experiment --train-seeds ...` trained once per
seed, with the across-seed mean, its hierarchical 95% interval (seeds, then trials within each
seed) and every seed's own value (`tables.seed_summary`, written as seeds.csv).

This module draws one dot per seed beside each arm's mean and interval, and says in words what
holds across the seeds. Reading and checking the run's files is `seed_files`; the curve over
demos `demo_curve`; pooling runs `pooling`; the grounding table `grounding`."""

from __future__ import annotations

import pandas as pd
from matplotlib.figure import Figure

from tap_core.errors import AnalysisError
from tap_core.evaluation.tables import ARM_PAIRS
from tap_core.plotting import percent_axes
from tap_core.scaling.arms import ARMS, bar_with_seeds, leader
from tap_core.scaling.seed_files import per_seed

SHOWN = {"simpler_avg_all": "SIMPLER Avg-All", "real_world_average": "five-scenario average"}


def _shown(df: pd.DataFrame) -> pd.DataFrame:
    """The rows the figure and the sentences use: each arm's headline metrics."""
    return df[df["metric"].isin(list(SHOWN)) & df["model"].isin(list(ARMS))]


def seeds_figure(df: pd.DataFrame) -> Figure:
    """One panel per headline metric (and real-world task): each arm's seeds as dots, its
    across-seed mean as a bar with the hierarchical 95% interval."""
    rows = _shown(df)
    if rows.empty:
        raise AnalysisError("the seed table has no SIMPLER Avg-All or five-scenario average row "
                            "of TAP (tap_stage2) or Standard BC (standard_bc)")
    panels = list(dict.fromkeys(zip(rows["metric"], rows["task"], strict=True)))
    arms = [a for a in ARMS if a in set(rows["model"])]
    fig = Figure(figsize=(3.2 * len(panels), 3.4), layout="constrained")
    for ax, (metric, task) in zip(fig.subplots(1, len(panels), squeeze=False)[0], panels,
                                  strict=True):
        part = rows[(rows["metric"] == metric) & (rows["task"] == task)]
        for x, arm in enumerate(arms):
            row = part[part["model"] == arm]
            if row.empty:
                continue
            r = row.iloc[0]
            bar_with_seeds(ax, x, r["mean"], r["ci_low"], r["ci_high"],
                            list(per_seed(r["per_seed"]).values()), f"C{x}")
        ax.set_xticks(range(len(arms)), [ARMS[a].replace(", ", ",\n") for a in arms],
                      fontsize=8)
        title = SHOWN[metric] + ("" if task == "all" else f"\n{task}")
        percent_axes(ax, "", "success %", title)
    return fig


def describe(df: pd.DataFrame) -> list[str]:
    """Sentences: per headline metric, each arm's mean [interval] over its seeds with the seeds'
    range, whether each pair's intervals (ARM_PAIRS) overlap, and which rows rest on one
    training run."""
    rows = _shown(df)
    lines = []
    for (metric, task), part in rows.groupby(["metric", "task"], sort=False):
        arms = {r["model"]: r for _, r in part.iterrows()}
        cells = []
        for arm, label in ARMS.items():
            if arm in arms:
                r = arms[arm]
                seeds = list(per_seed(r["per_seed"]).values())
                spread = (f", per seed {min(seeds):.0f}–{max(seeds):.0f}%" if len(seeds) > 1
                          else ", **1 seed**")
                cells.append(f"{label} {r['mean']:.1f}% [{r['ci_low']:.1f}, {r['ci_high']:.1f}]"
                             f" over {int(r['seeds'])} seed{'s' if r['seeds'] > 1 else ''}"
                             f"{spread}")
        where = SHOWN[metric] + ("" if task == "all" else f" ({task})")
        text = f"{where}: " + "; ".join(cells)
        pairs = [(a, b) for a, b in ARM_PAIRS if a in arms and b in arms]
        for a, b in pairs:
            named = "" if len(pairs) == 1 else f" of {ARMS[a]} and {ARMS[b]}"
            ahead = leader(arms, a, b)
            text += (f". The intervals{named} overlap: across seeds and trials the two arms "
                     "are not told apart" if ahead is None else
                     f". The intervals{named} do not overlap: {ahead} is ahead across seeds "
                     "and trials")
        lines.append(text + ("." if pairs else ""))
    return lines or ["The seed table has no headline rows of TAP or Standard BC."]


def percent_table(df: pd.DataFrame) -> pd.DataFrame:
    """The table as shown: metric, task, scenario, arm, seeds, mean [interval], per seed."""
    return df.assign(
        interval=[f"[{lo:.1f}, {hi:.1f}]" for lo, hi in zip(df["ci_low"], df["ci_high"],
                                                           strict=True)],
        per_seed=[", ".join(f"{'s' + k if k.isdigit() else 'one run'} {v:.0f}"
                            for k, v in per_seed(t).items()) for t in df["per_seed"]],
    )[["metric", "task", "scenario", "model", "seeds", "mean", "interval", "per_seed", "trials"]]
