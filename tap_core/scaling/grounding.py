"""A seed run's grounding table (grounding.csv, `tap experiment --grounding`): on the shared
table, the share of episodes whose first move, and whose lowest point, is on the named object,
per arm across seeds; read as an untrusted file, drawn, and said in words."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
from matplotlib.figure import Figure

from tap_core.errors import AnalysisError
from tap_core.evaluation.grounding import SHARES as GROUNDING_TABLE_SHARES
from tap_core.evaluation.protocol import EXPERT
from tap_core.evaluation.tables import ARM_PAIRS, checked_csv
from tap_core.plotting import percent_axes
from tap_core.scaling.arms import ARMS, bar_with_seeds, leader
from tap_core.scaling.seed_files import GROUNDING_FILE, per_seed

GROUNDING_SHARES = {"first_move": "first move on the named object",
                    "lowest": "lowest point on the named object",
                    "lowest_pair": "lowest point on the named pair"}
_SHARE_NAMES = [name for _, name in GROUNDING_TABLE_SHARES]  # GROUNDING_SHARES and success
_GROUNDING_COLUMNS = ("model", "task", "seeds", "episodes", *(
    f"{s}_{p}" for s in _SHARE_NAMES for p in ("pct", "low", "high", "per_seed")))


def read_grounding(source: Path | str | bytes, name: str = GROUNDING_FILE) -> pd.DataFrame:
    """A run's grounding.csv (`grounding.grounding_table`; an untrusted file), checked: its
    columns, seeds and episodes >= 1, each share a percentage with low <= pct <= high, and
    its per_seed empty (one run) or a JSON object of percentages."""
    numeric = ("seeds", "episodes", *(f"{s}_{p}" for s in _SHARE_NAMES for p in ("pct", "low",
                                                                                  "high")))
    df = checked_csv(source, _GROUNDING_COLUMNS, numeric, name)
    if (df["seeds"] < 1).any() or (df["episodes"] < 1).any():
        raise AnalysisError(f"{name}: seeds and episodes must be >= 1 in every row")
    for s in _SHARE_NAMES:
        low, pct, high = df[f"{s}_low"], df[f"{s}_pct"], df[f"{s}_high"]
        if not (low.ge(0) & high.le(100) & low.le(pct + 1e-9) & pct.le(high + 1e-9)).all():
            raise AnalysisError(f"{name}: {s}_low <= {s}_pct <= {s}_high must be percentages")
        df[f"{s}_per_seed"] = [json.dumps(per_seed(v, name)) if isinstance(v, str) and v.strip()
                               else "" for v in df[f"{s}_per_seed"]]
    return df


def _grounding_rows(df: pd.DataFrame) -> pd.DataFrame:
    """Both shared-table tasks together, the arms (then the expert, the measure's check)."""
    order = [*ARMS, EXPERT]
    rows = df[(df["task"] == "all") & df["model"].isin(order)]
    return rows.assign(_o=rows["model"].map(order.index)).sort_values("_o").drop(columns="_o")


def _seed_values(text: str) -> list[float]:
    """A grounding share's per-seed values ([] for a model of one run, whose cell is empty)."""
    return list(per_seed(text).values()) if text else []


def _arm_label(model: str) -> str:
    return ARMS.get(model, "expert" if model == EXPERT else model)


def grounding_figure(df: pd.DataFrame) -> Figure:
    """One panel per grounding share: each arm's across-seed share as a bar with its 95%
    interval and its seeds as dots, and the expert's beside them."""
    rows = _grounding_rows(df)
    if rows.empty:
        raise AnalysisError(f"the grounding table has no 'all' row of {', '.join(ARMS)} or the "
                            "expert")
    fig = Figure(figsize=(3.4 * len(GROUNDING_SHARES), 3.4), layout="constrained")
    for ax, (share, title) in zip(fig.subplots(1, len(GROUNDING_SHARES), squeeze=False)[0],
                                  GROUNDING_SHARES.items(), strict=True):
        for x, r in enumerate(rows.to_dict(orient="records")):
            bar_with_seeds(ax, x, r[f"{share}_pct"], r[f"{share}_low"], r[f"{share}_high"],
                            _seed_values(r[f"{share}_per_seed"]),
                            "0.6" if r["model"] == EXPERT else f"C{x}")
        ax.set_xticks(range(len(rows)), [_arm_label(m).replace(", ", ",\n")
                                         for m in rows["model"]], fontsize=8)
        percent_axes(ax, "", "% of shared-table episodes", title.replace(" on the", "\non the"))
    return fig


def describe_grounding(df: pd.DataFrame) -> list[str]:
    """Sentences: per grounding share, each arm's share [interval] with its seeds' range and
    whether each pair of arms (ARM_PAIRS) is told apart; then the expert's, which checks the
    measure."""
    rows = {r["model"]: r for r in _grounding_rows(df).to_dict(orient="records")}
    if not rows:
        return ["The grounding table has no row of both shared-table tasks."]
    lines = []
    for share, title in GROUNDING_SHARES.items():
        shown = {m: {"mean": r[f"{share}_pct"], "ci_low": r[f"{share}_low"],
                     "ci_high": r[f"{share}_high"]} for m, r in rows.items()}
        cells = []
        for model, r in rows.items():
            seeds = _seed_values(r[f"{share}_per_seed"])
            spread = (f", per seed {min(seeds):.0f}–{max(seeds):.0f}%" if len(seeds) > 1
                      else "")
            cells.append(f"{_arm_label(model)} {r[f'{share}_pct']:.0f}% [{r[f'{share}_low']:.0f}, "
                         f"{r[f'{share}_high']:.0f}]{spread}")
        text = f"{title[0].upper()}{title[1:]}: " + "; ".join(cells)
        for a, b in ARM_PAIRS:
            if a in shown and b in shown:
                ahead = leader(shown, a, b)
                text += (f". {ARMS[a]} and {ARMS[b]}: intervals overlap" if ahead is None else
                         f". {ARMS[a]} and {ARMS[b]}: {ahead} is ahead")
        lines.append(text + ".")
    return lines


def grounding_percent_table(df: pd.DataFrame) -> pd.DataFrame:
    """The grounding table as shown: model, task, seeds, episodes, each share with its
    interval."""
    out = df[["model", "task", "seeds", "episodes"]].copy()
    for share in _SHARE_NAMES:
        out[share.replace("_", " ")] = [f"{p:.0f}% [{lo:.0f}, {hi:.0f}]" for p, lo, hi in zip(
            df[f"{share}_pct"], df[f"{share}_low"], df[f"{share}_high"], strict=True)]
    return out
