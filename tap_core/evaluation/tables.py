"""Success tables from stored rows: Wilson intervals, the paper's SIMPLER and real-world layouts,
robustness curves, and the Markdown `tap report` prints beside the paper's numbers.

Tables never pool seed splits silently: each builder takes `split` ("test", "val", "unsplit"
or "all", which pools them on purpose) and refuses rows of several splits without one.

Training seeds: `tap experiment --train-seeds 0 1 2` stores each seed's policies as
`<model>@seed<N>` (`seeded_name`). Where rows carry several training seeds the Markdown tables
show each arm's across-seed mean with the hierarchical interval (seeds, then trials) and the
per-seed values beside it, plus McNemar's paired test of TAP vs BC (`seed_summary`,
`paired_table`); rows without a seed tag read as before."""

from __future__ import annotations

import io
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from statsmodels.stats.proportion import proportion_confint

from tap_core.errors import AnalysisError, ConfigError
from tap_core.evaluation.grids import sweep_point
from tap_core.evaluation.protocol import (
    EXPERT,
    PAPER_SCENARIOS,
    REAL_WORLD_TASKS,
    SIMPLER_TASKS,
    SPLITS,
    UNSPLIT_SEED,
)
from tap_core.evaluation.stats import TRAIN_SEED, hierarchical_bootstrap, mcnemar

SPLIT_CHOICES = ("test", "val", "unsplit", "all")  # what a table may show


# ----------------------------------------------------------------------------- splits
def split_labels(df: pd.DataFrame) -> pd.Series:
    """Each row's split, "unsplit" for rows without one (a store before schema 2 has none)."""
    if "split" not in df:
        return pd.Series("unsplit", index=df.index, dtype=object)
    return df["split"].astype(object).where(df["split"].notna(), "unsplit")


def select_split(df: pd.DataFrame, split: str | None) -> pd.DataFrame:
    """The rows of `split`; "all" keeps every row and marks them pooled on purpose; None
    leaves `df` as it is (the builders then refuse several splits)."""
    if split is None:
        return df
    if split not in SPLIT_CHOICES:
        raise ConfigError(f"split {split!r} is not one of {', '.join(SPLIT_CHOICES)}")
    if split == "all":
        return df.assign(split="all")
    return df[(split_labels(df) == split).to_numpy()]


def default_split(df: pd.DataFrame) -> str:
    """What a report shows unless told: test if the rows hold any, else all."""
    return "test" if (split_labels(df) == "test").any() else "all"


def split_caption(df: pd.DataFrame, split: str) -> str:
    """One line naming the split a report shows, its seeds and how many rows it holds."""
    counts = split_labels(df).value_counts()
    if split == "all" and len(counts) > 1:
        parts = ", ".join(f"{name} {int(counts[name])}" for name in
                          ("test", "val", "unsplit") if name in counts)
        return f"Split shown: all, the splits pooled ({parts} rows)."
    only = counts.index[0] if split == "all" and len(counts) else split
    seeds = (f"seeds {SPLITS[only].start}-{SPLITS[only].stop - 1}" if only in SPLITS
             else f"seeds from {UNSPLIT_SEED}, on which earlier choices were made")
    named = f"all (every row {only})" if split == "all" else split
    return f"Split shown: {named}: {seeds}; {int(counts.get(only, 0))} rows."


def _one_split(df: pd.DataFrame) -> None:
    names = sorted(set(split_labels(df)))
    if len(names) > 1:
        raise ConfigError(f"the rows hold several seed splits ({', '.join(names)}): pick one "
                          f"with split= (one of {', '.join(SPLIT_CHOICES)}; 'all' pools them)")


# ----------------------------------------------------------------------------- tables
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
        _one_split(df)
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
    _one_split(df)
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


# ----------------------------------------------------------------------------- training seeds
SEED_TAG = re.compile(r"^(?P<arm>.+)@seed(?P<seed>\d+)$")
UNTAGGED = "-"  # the train_seed of a row whose model names no training seed (the expert, say)
TAP, BC, PHI_ONLY = "tap_stage2", "standard_bc", "tap_phi_only"  # the experiment's arms
ARM_PAIRS = ((TAP, BC), (PHI_ONLY, BC), (PHI_ONLY, TAP))  # what McNemar compares, where present
SEED_TABLES = ("seeds.csv", "paired.csv")  # seed_summary's and paired_tables' files
SEED_RUN = "seeds.json"  # beside them when exported: the run they come from
SEED_EPISODES = "episodes.csv"  # beside them when exported: every test episode's outcome
EPISODE_COLUMNS = ("model", "task", "scenario", "seed", "success", "partial")
SEED_RUNS_DIR = "seeds"  # comparisons/seeds/<run>/: where a run's seed tables are exported
N_BOOT = 2000  # bootstrap replicates of the tables' across-seed intervals (numpy seed 0)


def seeded_name(model: str, train_seed: int) -> str:
    """The results-store name of `model` trained with `train_seed`: tap_stage2@seed1."""
    return f"{model}@seed{int(train_seed)}"


def has_train_seeds(df: pd.DataFrame | None) -> bool:
    """Whether any row's model names a training seed (`seeded_name`)."""
    if df is None or not len(df) or "model" not in df:
        return False
    return bool(df["model"].astype(str).str.fullmatch(SEED_TAG.pattern).any())


def with_train_seeds(df: pd.DataFrame) -> pd.DataFrame:
    """`df` with `model` the arm (the name without its seed tag) and a `train_seed` column: the
    tag's seed (an int), or UNTAGGED for a model without one."""
    names = df["model"].astype(str)
    found = names.str.extract(SEED_TAG.pattern)
    seeds = [int(s) if isinstance(s, str) else UNTAGGED for s in found["seed"]]
    return df.assign(model=found["arm"].where(found["arm"].notna(), names),
                     **{TRAIN_SEED: pd.Series(seeds, index=df.index, dtype=object)})


def seed_interval(rows: pd.DataFrame, value: str = "success", strata: tuple[str, ...] = ()):
    """The tables' across-seed interval of `value` (N_BOOT replicates, numpy seed 0)."""
    return hierarchical_bootstrap(rows, value=value, strata=strata, n_boot=N_BOOT, rng=0)


def _seed_row(metric: str, task: str, scenario: str, model: str, rows: pd.DataFrame,
              value: str = "success", strata: tuple[str, ...] = ()) -> dict[str, Any]:
    iv = seed_interval(rows, value, strata)
    return {"metric": metric, "task": task, "scenario": scenario, "model": model,
            "seeds": iv.n_seeds, "mean": 100 * iv.mean, "ci_low": 100 * iv.low,
            "ci_high": 100 * iv.high,
            "per_seed": json.dumps({str(k): round(100 * v, 2) for k, v in iv.per_seed.items()}),
            "trials": iv.trials}


SEED_COLUMNS = ("metric", "task", "scenario", "model", "seeds", "mean", "ci_low", "ci_high",
                "per_seed", "trials")


def seed_summary(df: pd.DataFrame, split: str | None = None,
                 metrics: tuple[str, ...] = ("real_world", "real_world_average",
                                             "simpler_entire", "simpler_avg_all")
                 ) -> pd.DataFrame:
    """Each arm's across-seed mean success (percent) with the hierarchical 95% interval
    (training seeds, then trials within each seed; `stats.hierarchical_bootstrap`) and the
    per-seed values (`per_seed`, JSON: seed -> percent). Metrics: real_world (per task and
    scenario), real_world_average (the five-scenario average: each seed's mean over its
    scenarios), simpler_entire (per SIMPLER task) and simpler_avg_all (SIMPLER Avg-All: each
    seed's mean over the four tasks of (partial + entire) / 2, scenario "standard"). A row
    of one seed has seeds == 1."""
    df = select_split(df, split)
    _one_split(df)
    df = with_train_seeds(df)
    rows = []
    real = df[df["task"].isin(REAL_WORLD_TASKS)]
    sim = df[df["task"].isin(SIMPLER_TASKS) & (df["scenario"] == "standard")]
    if "real_world" in metrics:
        for (task, scenario, model), g in real.groupby(["task", "scenario", "model"]):
            rows.append(_seed_row("real_world", task, scenario, model, g))
    if "real_world_average" in metrics:
        for (task, model), g in real.groupby(["task", "model"]):
            rows.append(_seed_row("real_world_average", task, "average", model, g,
                                  strata=("scenario",)))
    if "simpler_entire" in metrics:
        for (task, model), g in sim.groupby(["task", "model"]):
            rows.append(_seed_row("simpler_entire", task, "standard", model, g))
    if "simpler_avg_all" in metrics:
        both = sim.assign(avg_all=(sim["partial"].astype(float) + sim["success"].astype(float))
                          / 2)
        for model, g in both.groupby("model"):
            rows.append(_seed_row("simpler_avg_all", "all", "standard", model, g, "avg_all",
                                  strata=("task",)))
    return pd.DataFrame(rows, columns=list(SEED_COLUMNS))


PAIRED_COLUMNS = ("episodes", "train_seed", "a", "b", "pairs", "a_only", "b_only", "pvalue",
                  "exact")


def paired_table(df: pd.DataFrame, split: str | None = None, a: str = TAP,
                 b: str = BC) -> pd.DataFrame:
    """McNemar's test of arm `a` vs arm `b` on the same test episodes (success), per training
    seed and pooled (the seeds' discordant pairs summed; `stats.mcnemar`): over each real-world
    task's episodes (all its scenarios) and over the SIMPLER four (standard scenario)."""
    df = select_split(df, split)
    _one_split(df)
    df = with_train_seeds(df)
    scopes = {task: df[df["task"] == task] for task in REAL_WORLD_TASKS}
    scopes["SIMPLER four"] = df[df["task"].isin(SIMPLER_TASKS) & (df["scenario"] == "standard")]
    rows = []
    for name, part in scopes.items():
        left, right = part[part["model"] == a], part[part["model"] == b]
        if left.empty or right.empty:
            continue
        rows += paired_rows(mcnemar(left, right), name, a, b)
    return pd.DataFrame(rows, columns=list(PAIRED_COLUMNS))


def paired_rows(test, episodes: str, a: str, b: str) -> list[dict[str, Any]]:
    """A `stats.PairedTest` of arms a and b over `episodes` as PAIRED_COLUMNS rows: one per
    training seed, then the pooled one (none where no seed of both arms is paired)."""
    if not test.per_seed:
        return []
    return [{"episodes": episodes, "train_seed": seed, "a": a, "b": b, "pairs": t.pairs,
             "a_only": t.a_only, "b_only": t.b_only, "pvalue": t.pvalue, "exact": t.exact}
            for seed, t in [*test.per_seed.items(), ("pooled", test.pooled)]]


def paired_tables(df: pd.DataFrame, split: str | None = None) -> pd.DataFrame:
    """paired_table of every pair of ARM_PAIRS whose arms are both in `df`, one after the
    other."""
    parts = [paired_table(df, split, a, b) for a, b in ARM_PAIRS]
    parts = [p for p in parts if not p.empty]
    return pd.concat(parts, ignore_index=True) if parts else paired_table(df.iloc[:0], split)


def _seed_label(seed: Any) -> str:
    return f"s{seed}" if seed != UNTAGGED else "run"


def _per_seed_cell(row: pd.Series) -> str:
    values = json.loads(row["per_seed"])
    each = row["trials"] / max(1, row["seeds"])
    cells = ", ".join(f"{_seed_label(k if k == UNTAGGED else int(k))} {v:.0f}"
                      for k, v in values.items())
    return f"{cells} ({each:.0f} each)" if float(each).is_integer() else cells


def _seeds_cell(n: int) -> str:
    return "1 seed" if n == 1 else f"{n}"


def _mean_cell(row: pd.Series, digits: int = 0) -> str:
    return f"{row['mean']:.{digits}f} [{row['ci_low']:.{digits}f}, {row['ci_high']:.{digits}f}]"


def paired_markdown(table: pd.DataFrame) -> str:
    """The paired tests as Markdown: per pair of arms, a row per scope and training seed, then
    the pooled one."""
    return "\n\n".join(_pair_markdown(g) for _, g in table.groupby(["a", "b"], sort=False))


def _pair_markdown(table: pd.DataFrame) -> str:
    a, b = table["a"].iloc[0], table["b"].iloc[0]
    lines = [f"{a} vs {b}, paired on the same test episodes (McNemar; exact binomial on the "
             "discordant pairs when they are few, pooled: the seeds' discordant pairs summed):",
             "", f"| episodes | training seed | pairs | {a} only | {b} only | p |",
             "|---|---|---|---|---|---|"]
    for r in table.itertuples():
        seed = "pooled" if r.train_seed == "pooled" else _seed_label(r.train_seed)
        test = "exact" if r.exact else "chi-square"
        lines.append(f"| {r.episodes} | {seed} | {r.pairs} | {r.a_only} | {r.b_only} | "
                     f"{r.pvalue:.3g} ({test}) |")
    return "\n".join(lines)


SEED_INTERVAL = "95% over seeds, then trials"  # how the tables name the hierarchical interval


def real_world_seeds_markdown(df: pd.DataFrame, paper_dir: Path) -> str:
    """real_world_markdown for rows of several training seeds: each arm's across-seed mean with
    the hierarchical interval and the per-seed values, the five-scenario averages likewise,
    and TAP vs BC paired per task."""
    paper = pd.read_csv(paper_dir / "tap_real_world_results.csv")
    summary = seed_summary(df, metrics=("real_world", "real_world_average"))
    ours = summary[summary["metric"] == "real_world"]
    lines = [f"| task | scenario | model | seeds | ours: mean success % [{SEED_INTERVAL}] | "
             "per seed % | paper % |", "|---|---|---|---|---|---|---|"]
    for _, r in ours.sort_values(["task", "scenario", "model"]).iterrows():
        paper_value = _paper_value(paper, r.task, PAPER_SCENARIO_NAMES.get(r.scenario), r.model)
        lines.append(f"| {r.task} | {r.scenario} | {r.model} | {_seeds_cell(r.seeds)} | "
                     f"{_mean_cell(r)} | {_per_seed_cell(r)} | {paper_value} |")
    lines += ["", f"Averaged over the five scenarios (success %, each seed's mean over its "
              f"scenarios; {SEED_INTERVAL}):", "",
              "| task | model | seeds | ours | per seed | paper |", "|---|---|---|---|---|---|"]
    averages = summary[summary["metric"] == "real_world_average"]
    for _, r in averages.sort_values(["task", "model"]).iterrows():
        values = ", ".join(f"{_seed_label(k if k == UNTAGGED else int(k))} {v:.1f}"
                           for k, v in json.loads(r.per_seed).items())
        lines.append(f"| {r.task} | {r.model} | {_seeds_cell(r.seeds)} | {_mean_cell(r, 1)} | "
                     f"{values} | {_paper_value(paper, r.task, 'average', r.model)} |")
    paired = paired_tables(df)
    paired = paired[paired["episodes"].isin(REAL_WORLD_TASKS)]
    if not paired.empty:
        lines += ["", paired_markdown(paired)]
    return "\n".join(lines)


def simpler_seeds_markdown(df: pd.DataFrame, paper_dir: Path) -> str:
    """simpler_markdown for rows of several training seeds: the paper's columns as the mean
    over each arm's seeds, Avg-All's hierarchical interval and per-seed values beside them,
    the paper's rows, and TAP vs BC paired on the SIMPLER four."""
    per_seed = simpler_table(df)  # a row per arm and training seed
    paper = pd.read_csv(paper_dir / "tap_simpler_main_results.csv")
    paper = paper[paper.model.isin(["Standard BC", "TAP-20k episodes"])]
    cols = [c for c in paper.columns if c not in ("type", "model")]
    if per_seed.empty:
        return simpler_markdown(df.iloc[:0], paper_dir)
    per_seed = with_train_seeds(per_seed)
    avg = seed_summary(df, metrics=("simpler_avg_all",)).set_index("model")
    lines = ["| model | seeds | " + " | ".join(cols) + f" | avg_all [{SEED_INTERVAL}] | "
             "avg_all per seed |", "|---" * (len(cols) + 4) + "|"]
    for model, g in per_seed.groupby("model", sort=False):
        means = [float(g[c].mean()) if c in g else float("nan") for c in cols]
        r = avg.loc[model]
        values = ", ".join(f"{_seed_label(k if k == UNTAGGED else int(k))} {v:.1f}"
                           for k, v in json.loads(r.per_seed).items())
        lines.append(f"| ours: {model} | {_seeds_cell(int(r.seeds))} | "
                     + " | ".join(f"{v:.1f}" for v in means)
                     + f" | {_mean_cell(r, 1)} | {values} |")
    lines += [f"| paper: {r.model} | - | " + " | ".join(f"{r[c]:.1f}" for c in cols) + " | - | - |"
              for _, r in paper.iterrows()]
    n = int(per_seed["trials_per_task"].min()) if "trials_per_task" in per_seed else 0
    text = "\n".join(lines) + (f"\n\nOurs: {n} trials per task and training seed (SIMPLER uses "
                               "24 layouts); a column is the mean over the arm's seeds.")
    paired = paired_tables(df)
    paired = paired[paired["episodes"] == "SIMPLER four"]
    if not paired.empty:
        text += "\n\n" + paired_markdown(paired)
    return text


def headline_seeds_markdown(df: pd.DataFrame) -> str:
    """headline_markdown for rows of several training seeds: across-seed means with the
    hierarchical interval, the seeds, and the pooled McNemar p of TAP vs BC."""
    summary = seed_summary(df)
    summary = summary[summary["model"] != EXPERT]

    def cell(r, digits=0):
        seeds = "1 seed" if r["seeds"] == 1 else f"{r['seeds']} seeds"
        return f"{r['model']} {_mean_cell(r, digits).replace(' [', '% [', 1)} ({seeds})"

    lines = []
    for metric, label in (("real_world", "standard scenario"),
                          ("real_world_average", "averaged over the five scenarios")):
        part = summary[(summary["metric"] == metric)
                       & summary["scenario"].isin(["standard", "average"])]
        for task, g in part.groupby("task"):
            digits = 1 if metric == "real_world_average" else 0
            lines.append(f"- {task}, {label}: " + ", ".join(cell(r, digits) for _, r in
                                                            g.iterrows()) + ".")
    sim = summary[summary["metric"] == "simpler_avg_all"]
    if not sim.empty:
        lines.append("- SIMPLER Avg-All: " + ", ".join(cell(r, 1) for _, r in sim.iterrows())
                     + ".")
    pooled = paired_tables(df)
    pooled = pooled[pooled["train_seed"] == "pooled"]
    for (a, b), g in pooled.groupby(["a", "b"], sort=False):
        lines.append(f"- {a} vs {b}, McNemar pooled over the seeds: " + ", ".join(
            f"{r.episodes} p = {r.pvalue:.3g} ({r.a_only} vs {r.b_only} discordant)"
            for r in g.itertuples()) + ".")
    if not pooled.empty:
        lines.append(f"- Intervals: {SEED_INTERVAL}.")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- curves, tables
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
    import seaborn as sns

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


PAPER_SCENARIO_NAMES = dict(zip(PAPER_SCENARIOS, (
    "standard", "initial_state_perturbation", "visual_distractors", "background_texture_shift",
    "viewpoint_variation"), strict=True))


PAPER_TASK_NAMES = {"put_carrot_on_plate": "carrot_on_plate",
                    "push_pumpkin_left": "push_pumpkin_left"}


MODEL_COLUMNS = {"tap_stage2": "tap", "standard_bc": "from_scratch"}


def real_world_markdown(df: pd.DataFrame, paper_dir: Path) -> str:
    """Success per task and scenario: ours (with Wilson 95% and n) beside the paper's; rows of
    several training seeds: real_world_seeds_markdown."""
    if has_train_seeds(df):
        return real_world_seeds_markdown(df, paper_dir)
    paper = pd.read_csv(paper_dir / "tap_real_world_results.csv")
    ours = real_world_table(df)
    lines = ["| task | scenario | model | ours: success % [Wilson 95%] (n) | paper % |",
             "|---|---|---|---|---|"]
    for _, r in ours.sort_values(["task", "scenario", "model"]).iterrows():
        paper_value = _paper_value(paper, r.task, PAPER_SCENARIO_NAMES.get(r.scenario), r.model)
        lines.append(f"| {r.task} | {r.scenario} | {r.model} | {r.rate:.0f} "
                     f"[{r.ci_low:.0f}, {r.ci_high:.0f}] ({r.trials}) | {paper_value} |")
    lines += ["", "Averaged over the five scenarios (success %):", "",
              "| task | model | ours | paper |", "|---|---|---|---|"]
    for (task, model), g in ours.groupby(["task", "model"]):
        paper_value = _paper_value(paper, task, "average", model)
        lines.append(f"| {task} | {model} | {g.rate.mean():.1f} | {paper_value} |")
    return "\n".join(lines)


def _paper_value(paper: pd.DataFrame, task: str, scenario: str | None, model: str) -> str:
    """The paper's success % for our task / model in its scenario row, or '-' if it has none."""
    ref = paper[(paper.task == PAPER_TASK_NAMES.get(task)) & (paper.scenario == scenario)]
    col = MODEL_COLUMNS.get(model)
    return f"{ref[col].iloc[0]:g}" if col and len(ref) else "-"


def simpler_markdown(df: pd.DataFrame, paper_dir: Path) -> str:
    """The SIMPLER layout: ours (Partial / Entire per task, averages) and the paper's rows;
    rows of several training seeds: simpler_seeds_markdown."""
    if has_train_seeds(df):
        return simpler_seeds_markdown(df, paper_dir)
    ours = simpler_table(df)
    paper = pd.read_csv(paper_dir / "tap_simpler_main_results.csv")
    paper = paper[paper.model.isin(["Standard BC", "TAP-20k episodes"])]
    cols = [c for c in paper.columns if c not in ("type", "model")]
    rows = [("ours: " + r.model, [r.get(c, float("nan")) for c in cols])
            for _, r in ours.iterrows()]
    rows += [("paper: " + r.model, [r[c] for c in cols]) for _, r in paper.iterrows()]
    lines = ["| model | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(f"{v:.1f}" for v in values) + " |"
              for name, values in rows]
    n = int(ours["trials_per_task"].min()) if "trials_per_task" in ours else 0
    return "\n".join(lines) + f"\n\nOurs: {n} trials per task (SIMPLER uses 24 layouts)."


def policy_failures(df: pd.DataFrame) -> pd.DataFrame:
    """The failed episodes of the policies (the scripted expert's left out)."""
    return df[~df["success"].astype(bool) & (df["model"] != EXPERT)]


def failure_split(df: pd.DataFrame) -> str:
    """Automatic suggestions over the failures, by model (the paper: ~25% execution)."""
    fails = policy_failures(df)
    if fails.empty:
        return "No failures."
    table = pd.crosstab(fails["model"], fails["suggestion_category"].fillna("none"))
    return table.to_string()


def failure_subtypes(df: pd.DataFrame) -> str:
    """The automatic suggestions' subtypes over the policies' failures, one column per arm
    (its training seeds together), rows by category then subtype."""
    if has_train_seeds(df):
        df = with_train_seeds(df)
    fails = policy_failures(df)
    if fails.empty:
        return "No failures."
    category = fails["suggestion_category"].fillna("unclear").rename("category")
    subtype = fails["suggestion_subtype"].fillna("-").rename("subtype")
    return pd.crosstab([category, subtype], fails["model"]).to_string()


# ----------------------------------------------------------------------------- README block
REPORT_BEGIN = "<!-- tap report --markdown -->"
REPORT_END = "<!-- /tap report -->"


def report_markdown(df: pd.DataFrame, paper_dir: Path, split: str | None = None,
                    fixtures: Path | None = None) -> str:
    """The README's whole results block, from the stores: headline numbers, the real-world
    and SIMPLER tables beside the paper's and the execution / semantic split of the automatic
    suggestions; with `fixtures` (the folder `df` is the store of) also the demos its
    checkpoints were trained on and its size, measured from disk. A test checks that the
    README's block between REPORT_BEGIN and REPORT_END equals it, so the printed numbers
    cannot drift. With `split` the rows are those of that split and the block's header names
    it (split None: rows of one split, as given, and no such line)."""
    caption = [] if split is None else [split_caption(df, split)]
    df = select_split(df, split)
    _one_split(df)
    headline = [headline_markdown(df)]
    if fixtures is not None:
        headline += [demos_markdown(fixtures), size_markdown(fixtures)]
    parts = [
        "_Generated by `tap report --markdown` from the results store, `fixtures/paper/` and "
        "the checkpoints' sidecars; a test checks that this block matches them._", *caption,
        "\n".join(headline),
        "#### Real-world protocol\n\n" + real_world_markdown(df, paper_dir),
        "#### SIMPLER layout\n\n" + simpler_markdown(df, paper_dir),
        "#### Automatic failure suggestions\n\n" + suggestion_shares_markdown(df),
    ]
    return "\n\n".join(parts)


def replace_report_block(text: str, block: str) -> str:
    """`text` (a README) with what lies between REPORT_BEGIN and REPORT_END replaced by
    `block`; refuses a text without exactly one pair of markers."""
    if text.count(REPORT_BEGIN) != 1 or text.count(REPORT_END) != 1:
        raise ConfigError(f"the file must hold {REPORT_BEGIN} and {REPORT_END} once each")
    head, rest = text.split(REPORT_BEGIN, 1)
    return f"{head}{REPORT_BEGIN}\n{block.strip()}\n{REPORT_END}{rest.split(REPORT_END, 1)[1]}"


def headline_markdown(df: pd.DataFrame) -> str:
    """Bullets: standard-scenario success per real-world task, five-scenario averages and
    SIMPLER Avg-All per policy (the expert is the ceiling and left out); rows of several
    training seeds: headline_seeds_markdown."""
    if has_train_seeds(df):
        return headline_seeds_markdown(df)
    real = real_world_table(df)
    real = real[real["model"] != "expert"]
    lines = []
    for task, g in real[real["scenario"] == "standard"].groupby("task"):
        cells = [f"{r.model} {r.rate:.0f}% [{r.ci_low:.0f}, {r.ci_high:.0f}] ({r.trials} trials)"
                 for r in g.itertuples()]
        lines.append(f"- {task}, standard scenario: " + ", ".join(cells) + ".")
    for task, g in real.groupby("task"):
        means = g.groupby("model")["rate"].mean()
        lines.append(f"- {task}, averaged over the five scenarios: "
                     + ", ".join(f"{m} {v:.1f}%" for m, v in means.items()) + ".")
    sim = simpler_table(df)
    if "avg_all" in sim:
        sim = sim[sim["model"] != "expert"]
        lines.append("- SIMPLER Avg-All: " + ", ".join(
            f"{r.model} {r.avg_all:.1f}%" for r in sim.itertuples()) + ".")
    return "\n".join(lines)


def demos_markdown(fixtures: Path) -> str:
    """What Stage 2 and Standard BC were trained on, from their sidecars' provenance: demos,
    and the episodes / transitions held out for validation (whole episodes)."""
    from tap_core.data.datasets import split_episodes

    lines = []
    for name in ("stage2", "bc"):
        sidecar = fixtures / "checkpoints" / f"{name}.json"
        if not sidecar.is_file():
            continue
        prov = json.loads(sidecar.read_text())["provenance"]
        data, val_fraction = prov["data"], prov["train_config"]["val_fraction"]
        train, val = split_episodes(list(range(data["episodes"])), val_fraction,
                                    prov["train_config"]["seed"])
        lines.append(
            f"- `{name}` trained on {len(train)} of {data['episodes']} expert demos "
            f"({data['train_transitions']:,} transitions); {len(val)} demos "
            f"({data['val_transitions']:,} transitions) were held out for validation "
            f"(val_fraction {val_fraction:g}), so about {round(200 * (1 - val_fraction))} of "
            "each 200-demo task are trained on.")
    return "\n".join(lines)


def size_markdown(fixtures: Path) -> str:
    """The size of the fixtures folder, measured from disk."""
    files = [p for p in fixtures.rglob("*") if p.is_file()]
    total = sum(p.stat().st_size for p in files)
    return f"- `fixtures/` holds {len(files)} files, {total / 1e6:.0f} MB in all."


def suggestion_shares_markdown(df: pd.DataFrame) -> str:
    """Counts per model and the execution / semantic shares of the automatic suggestions over
    the policies' failures, with `shares()` of the Failure labelling page (unclear is counted
    but left out of the shares, as the paper's split is over execution + semantic). Rows of
    several training seeds count by arm, over all its seeds."""
    from tap_core.failures.agreement import shares

    if has_train_seeds(df):
        df = with_train_seeds(df)
    fails = policy_failures(df)
    if fails.empty:
        return "No policy failures: nothing for the suggestions to split."
    ref = fails.assign(category=fails["suggestion_category"].fillna("unclear"), all="all")
    table = pd.concat([shares(ref, by=("model",)),
                       shares(ref, by=("all",)).rename(columns={"all": "model"})])
    lines = ["| model | execution | semantic | unclear | execution share | semantic share |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r.model} | {r.execution} | {r.semantic} | {r.unclear} | "
              f"{r.execution_share:.0%} | {r.semantic_share:.0%} |" for r in table.itertuples()]
    total = table.iloc[-1]
    lines += ["", f"The automatic suggestions put {total.execution_share:.0%} of the "
              f"{total.execution + total.semantic} decided policy failures in execution and "
              f"{total.semantic_share:.0%} in semantic ({total.unclear} of {len(fails)} are "
              "unclear and left out, as the workbench's shares do; the paper's hand labels: "
              "about 25% / 75%). These are suggestions from the simulator's state, not human "
              "labels: label them on the Failure labelling page."]
    return "\n".join(lines)
