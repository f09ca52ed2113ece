"""Tables over training seeds: `tap experiment --train-seeds 0 1 2` stores each seed's policies as
`<model>@seed<N>` (`seeded_name`). Each arm's across-seed mean with the hierarchical interval
(seeds, then trials) and the per-seed values (`seed_summary`), McNemar's paired test of the
arms on the same test episodes (`paired_table`), and their Markdown cells."""

from __future__ import annotations

import json
import re
from typing import Any

import pandas as pd

from tap_core.evaluation.protocol import REAL_WORLD_TASKS, SIMPLER_TASKS
from tap_core.evaluation.stats import TRAIN_SEED, hierarchical_bootstrap, mcnemar
from tap_core.evaluation.tables.splits import one_split, select_split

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
    one_split(df)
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
    one_split(df)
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


def seed_label(seed: Any) -> str:
    return f"s{seed}" if seed != UNTAGGED else "run"


def per_seed_cell(row: pd.Series) -> str:
    values = json.loads(row["per_seed"])
    each = row["trials"] / max(1, row["seeds"])
    cells = ", ".join(f"{seed_label(k if k == UNTAGGED else int(k))} {v:.0f}"
                      for k, v in values.items())
    return f"{cells} ({each:.0f} each)" if float(each).is_integer() else cells


def seeds_cell(n: int) -> str:
    return "1 seed" if n == 1 else f"{n}"


def mean_cell(row: pd.Series, digits: int = 0) -> str:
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
        seed = "pooled" if r.train_seed == "pooled" else seed_label(r.train_seed)
        test = "exact" if r.exact else "chi-square"
        lines.append(f"| {r.episodes} | {seed} | {r.pairs} | {r.a_only} | {r.b_only} | "
                     f"{r.pvalue:.3g} ({test}) |")
    return "\n".join(lines)


SEED_INTERVAL = "95% over seeds, then trials"  # how the tables name the hierarchical interval
