"""The training-seed comparison: each arm of `tap experiment --train-seeds ...` trained once per
seed, with the across-seed mean, its hierarchical 95% interval (seeds, then trials within each
seed) and every seed's own value (`tables.seed_summary`, written as seeds.csv).

This module reads that CSV, checks it (it is a file like any other: numbers must be numbers,
`per_seed` a JSON object of seed -> percent), draws one dot per seed beside each arm's mean
and interval, and says in words what holds across the seeds."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pandas as pd
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from tap_core.errors import AnalysisError
from tap_core.evaluation.grounding import SHARES as GROUNDING_TABLE_SHARES
from tap_core.evaluation.grounding import TABLE_FILE as GROUNDING_TABLE
from tap_core.evaluation.protocol import EXPERT
from tap_core.evaluation.stats import McNemar, PairedTest, mcnemar_counts
from tap_core.evaluation.tables import (
    ARM_PAIRS,
    BC,
    EPISODE_COLUMNS,
    PAIRED_COLUMNS,
    PHI_ONLY,
    SEED_COLUMNS,
    SEED_EPISODES,
    SEED_RUN,
    SEED_RUNS_DIR,
    SEED_TABLES,
    SEED_TAG,
    TAP,
    UNTAGGED,
    checked_csv,
    paired_rows,
    seed_summary,
    seeded_name,
)
from tap_core.jsontypes import is_int, is_number
from tap_core.plotting import percent_axes

FILE, PAIRED_FILE = SEED_TABLES
SHOWN = {"simpler_avg_all": "SIMPLER Avg-All", "real_world_average": "five-scenario average"}
ARMS = {TAP: "TAP (Stage 2)", BC: "Standard BC", PHI_ONLY: "TAP, Stage 1's φ only"}


def read_seeds(source: Path | str | bytes, name: str = "training seeds") -> pd.DataFrame:
    """seeds.csv (a path or its bytes), checked: its columns, numbers, seeds >= 1, percentages
    in [0, 100] with ci_low <= mean <= ci_high, and per_seed a JSON object of numbers."""
    df = checked_csv(source, SEED_COLUMNS, ("seeds", "mean", "ci_low", "ci_high", "trials"), name)
    if (df["seeds"] < 1).any() or (df["trials"] < 1).any():
        raise AnalysisError(f"{name}: seeds and trials must be >= 1 in every row")
    pct = df[["mean", "ci_low", "ci_high"]]
    if not (pct.ge(0) & pct.le(100)).all().all() or (df["ci_low"] > df["mean"] + 1e-9).any() \
            or (df["mean"] > df["ci_high"] + 1e-9).any():
        raise AnalysisError(f"{name}: mean, ci_low and ci_high are percentages with "
                            "ci_low <= mean <= ci_high")
    return df.assign(per_seed=[json.dumps(per_seed(v, name)) for v in df["per_seed"]])


def per_seed(text, name: str = "training seeds") -> dict[str, float]:
    """A row's per_seed JSON as {seed: percent}; AnalysisError unless it is one."""
    try:
        values = json.loads(str(text))
    except ValueError as err:
        raise AnalysisError(f"{name}: per_seed {str(text)[:40]!r} is not JSON") from err
    if not isinstance(values, dict) or not all(
            is_number(v) and 0 <= v <= 100
            for v in values.values()):
        raise AnalysisError(f"{name}: per_seed must map each seed to a percentage")
    return {str(k): float(v) for k, v in values.items()}


RUN_FILE = SEED_RUN  # beside seeds.csv: the run it was measured on (experiment.seed_run)
RUN_INTS = ("real_world_demos", "simpler_demos", "stage1_steps", "stage2_steps")
RUNS_DIR = SEED_RUNS_DIR  # comparisons/seeds/<run>/: one folder per exported run


def find_runs(comparisons: Path) -> list[Path]:
    """The folders of a workspace's comparisons/ that hold a seeds.csv: comparisons/seeds/<run>/
    of each exported run (by name; a folder that resolves outside comparisons/ is skipped), then
    comparisons/ itself where an older export put seeds.csv there."""
    base = Path(comparisons)
    top = base.resolve()
    runs = sorted(p for p in (base / RUNS_DIR).glob("*") if p.is_dir()
                  and p.resolve().is_relative_to(top) and (p / FILE).is_file())
    return runs + ([base] if (base / FILE).is_file() else [])


def read_run(path: Path, name: str = RUN_FILE) -> dict:
    """A seeds.json (an untrusted file), checked: RUN_INTS as non-negative integers,
    train_seeds a list of integers, shared_stage1 a boolean, stage1_until_r2 null or in (0, 1)
    and stage1_trained_steps step counts, grounding a boolean, stage1_sha256 a list of the
    Stage 1 weights' digests, pooled_from (a pooled run's parts: folder name -> training
    seeds) and DATA (these absent from older exports); arms kept only where known."""
    try:
        run = json.loads(Path(path).read_text()[:10_000])
    except (OSError, ValueError) as err:
        raise AnalysisError(f"{name}: not readable as JSON ({err})") from err
    ok = (isinstance(run, dict) and all(_count(run.get(k)) for k in RUN_INTS)
          and isinstance(run.get("shared_stage1"), bool)
          and isinstance(run.get("train_seeds"), list)
          and all(is_int(t) for t in run["train_seeds"]))
    if not ok:
        raise AnalysisError(f"{name}: needs {', '.join(RUN_INTS)} (integers), train_seeds "
                            "(a list of integers) and shared_stage1 (true / false)")
    arms = [a for a in run.get("arms", []) if a in ARMS] if isinstance(
        run.get("arms"), list) else []
    r2, trained = run.get("stage1_until_r2"), run.get("stage1_trained_steps", [])
    if not (r2 is None or isinstance(r2, float) and 0 < r2 < 1) or not (
            isinstance(trained, list) and all(_count(t) for t in trained)):
        raise AnalysisError(f"{name}: stage1_until_r2 must be null or a number in (0, 1) and "
                            "stage1_trained_steps a list of step counts")
    grounding = run.get("grounding", False)
    if not isinstance(grounding, bool):
        raise AnalysisError(f"{name}: grounding must be true or false")
    sha = run.get("stage1_sha256", [])
    if not (isinstance(sha, list) and all(isinstance(h, str) and SHA256.fullmatch(h)
                                          for h in sha)):
        raise AnalysisError(f"{name}: stage1_sha256 must be a list of SHA-256 hex digests")
    data = {k: run.get(k) for k in DATA}
    if not ((data["scale"] is None or isinstance(data["scale"], str)
             and PART_NAME.fullmatch(data["scale"]))
            and (data["data_seed"] is None or is_int(data["data_seed"]))
            and (data["p_object"] is None or is_number(data["p_object"])
                 and 0 <= data["p_object"] <= 1)):
        raise AnalysisError(f"{name}: scale must be a name, data_seed an integer and p_object "
                            "a number in [0, 1]")
    pooled = run.get("pooled_from", {})
    if not (isinstance(pooled, dict) and all(
            isinstance(k, str) and PART_NAME.fullmatch(k) and isinstance(v, list)
            and all(is_int(t) for t in v) for k, v in pooled.items())):
        raise AnalysisError(f"{name}: pooled_from must map each part's folder name to its "
                            "training seeds")
    return {**{k: run[k] for k in RUN_INTS}, "train_seeds": run["train_seeds"],
            "shared_stage1": run["shared_stage1"], "arms": arms, "stage1_until_r2": r2,
            "stage1_trained_steps": trained, "grounding": grounding, "stage1_sha256": sha,
            "pooled_from": pooled, **data}


DATA = ("scale", "data_seed", "p_object")  # the run's data, where recorded (null: older export)
SHA256 = re.compile(r"[0-9a-f]{64}")
PART_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")  # a run folder's name


def _count(value) -> bool:
    """Whether a JSON value is a non-negative integer."""
    return is_int(value) and value >= 0


def stage1_recipe(run: dict) -> str:
    """A run's Stage 1 in words (a `read_run` dict): its step count, or the R² rule with its
    bound and where each Stage 1 stopped."""
    if run["stage1_until_r2"] is None:
        return f"{run['stage1_steps']:,} Stage 1 steps"
    stopped = ", ".join(f"{t:,}" for t in run["stage1_trained_steps"])
    return (f"Stage 1 until its validation dx, dy, dz R² reached {run['stage1_until_r2']:g} "
            f"(at most {run['stage1_steps']:,} steps" + (f"; stopped at {stopped}" if stopped
                                                         else "") + ")")


def describe_run(path: Path, name: str = RUN_FILE) -> str:
    """One sentence on the run seeds.csv comes from, from its seeds.json (`read_run`: only
    numbers, booleans and known names are repeated)."""
    run = read_run(path, name)
    stage1 = ("a Stage 1 per seed" if not run["shared_stage1"] else
              "one Stage 1 per pooled part, shared by its seeds: one recipe on one data seed"
              if run["pooled_from"] else "one Stage 1 shared by every seed")
    return (f"Measured on {run['real_world_demos']} demos per real-world task "
            f"({run['simpler_demos']} per other SIMPLER task"
            + (" and per shared-table task" if run["grounding"] else "")
            + f"), {run['stage2_steps']:,} Stage 2 "
            f"/ BC steps and {stage1_recipe(run)} ({stage1}); training seeds "
            f"{', '.join(map(str, run['train_seeds']))}"
            + (f"; arms: {', '.join(ARMS[a] for a in run['arms'])}" if run["arms"] else "")
            + (f"; pooled from the exported runs {_parts_text(run['pooled_from'])}"
               + ("" if (Path(path).parent / EPISODES_FILE).is_file() else f" ({POOL_NOTE})")
               if run["pooled_from"] else "") + ".")


def _parts_text(pooled: dict[str, list[int]]) -> str:
    return ", ".join(f"{name} (seeds {', '.join(map(str, seeds))})"
                     for name, seeds in pooled.items())


def run_label(folder: Path) -> str:
    """How a run folder is named on the page: its seeds.json's demo count, else its name."""
    try:
        return f"{read_run(folder / RUN_FILE)['real_world_demos']} demos ({folder.name})"
    except AnalysisError:
        return folder.name


# ----------------------------------------------------------------------------- across runs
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
    fig.legend(handles=handles, loc="outside lower center", fontsize=7, ncol=ncol,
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
            ahead = _ahead(arms, TAP, BC)
            text += ("; TAP's and BC's intervals overlap" if ahead is None else
                     f"; TAP's and BC's intervals do not overlap: {ahead} is ahead")
        lines.append(text + ".")
    return lines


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
            _bar_with_seeds(ax, x, r["mean"], r["ci_low"], r["ci_high"],
                            list(per_seed(r["per_seed"]).values()), f"C{x}")
        ax.set_xticks(range(len(arms)), [ARMS[a].replace(", ", ",\n") for a in arms],
                      fontsize=8)
        title = SHOWN[metric] + ("" if task == "all" else f"\n{task}")
        percent_axes(ax, "", "success %", title)
    return fig


def _bar_with_seeds(ax, x: float, mean: float, low: float, high: float, seeds: list[float],
                    colour: str) -> None:
    """An arm's across-seed mean as a bar with its interval, and its seeds as dots beside."""
    ax.bar(x, mean, width=0.55, alpha=0.35, color=colour)
    ax.errorbar(x, mean, yerr=[[mean - low], [high - mean]], color="black", capsize=4, lw=1)
    offsets = [0.12 * (i - (len(seeds) - 1) / 2) for i in range(len(seeds))]
    ax.scatter([x + o for o in offsets], seeds, color=colour, zorder=3, s=18)


def _ahead(rows: dict, a: str, b: str) -> str | None:
    """The label of whichever of arms `a` and `b` is ahead where their intervals (rows by
    arm) do not overlap; None where they do (bounds that touch overlap)."""
    ra, rb = rows[a], rows[b]
    if ra["ci_low"] <= rb["ci_high"] and rb["ci_low"] <= ra["ci_high"]:
        return None
    return ARMS[a if ra["mean"] > rb["mean"] else b]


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
                spread = (f", seeds {min(seeds):.0f}–{max(seeds):.0f}" if len(seeds) > 1
                          else ", **1 seed**")
                cells.append(f"{label} {r['mean']:.1f}% [{r['ci_low']:.1f}, {r['ci_high']:.1f}]"
                             f" over {int(r['seeds'])} seed{'s' if r['seeds'] > 1 else ''}"
                             f"{spread}")
        where = SHOWN[metric] + ("" if task == "all" else f" ({task})")
        text = f"{where}: " + "; ".join(cells)
        pairs = [(a, b) for a, b in ARM_PAIRS if a in arms and b in arms]
        for a, b in pairs:
            named = "" if len(pairs) == 1 else f" of {ARMS[a]} and {ARMS[b]}"
            ahead = _ahead(arms, a, b)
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


# ----------------------------------------------------------------------------- pooling
PARTS_DIR = "parts"  # a pooled run's folder keeps each exported part in parts/<name>/
RECIPE = (*RUN_INTS, "shared_stage1", "stage1_until_r2", "arms")  # what pooled runs share
POOLED_METRICS = ("real_world", "real_world_average", "simpler_entire")
EPISODES_FILE = SEED_EPISODES  # every test episode's outcome, where the export holds it
MAX_TRIALS = 100_000  # per cell and seed: what a table to pool may claim
MAX_EPISODES_BYTES = 50_000_000  # what an episodes.csv to pool may weigh
POOL_NOTE = ("SIMPLER Avg-All is not pooled: it needs each episode's partial success, which "
             "a part exported before episodes.csv does not hold")


def read_paired(source: Path | str | bytes, name: str = "paired.csv") -> pd.DataFrame:
    """paired.csv (`tables.paired_tables`; an untrusted file), checked: its columns, counts
    that are whole numbers >= 0 with a_only + b_only <= pairs, p-values in [0, 1]."""
    df = checked_csv(source, PAIRED_COLUMNS, ("pairs", "a_only", "b_only", "pvalue"), name)
    counts = df[["pairs", "a_only", "b_only"]]
    seeds = df["train_seed"].astype(str)
    if not ((counts >= 0) & (counts % 1 == 0)).all().all() or (
            df["a_only"] + df["b_only"] > df["pairs"]).any() or not df["pvalue"].between(
            0, 1).all() or not (seeds.str.fullmatch(r"\d{1,9}") | (seeds == "pooled")).all():
        raise AnalysisError(f"{name}: pairs, a_only and b_only must be counts with a_only + "
                            "b_only <= pairs, pvalue in [0, 1] and train_seed a seed or "
                            "'pooled'")
    return df.assign(train_seed=seeds)


def _episodes(df: pd.DataFrame, name: str) -> pd.DataFrame:
    """The test outcomes a seeds.csv's per-cell rows (real_world, simpler_entire) stand for:
    per cell and training seed, as many successes as its percentage of its trials (every seed
    ran the same trials; a SIMPLER task's standard scene that is a real-world task's cell too
    counted once). AnalysisError where a percentage is not a count of those trials."""
    out, cells = [], set()
    for r in df[df["metric"].isin(["real_world", "simpler_entire"])].to_dict(orient="records"):
        cell = (r["task"], r["scenario"], r["model"])
        if cell in cells:
            continue
        cells.add(cell)
        n = r["trials"] / r["seeds"]
        if not float(n).is_integer() or n > MAX_TRIALS:
            raise AnalysisError(f"{name}: {r['model']} on {r['task']} / {r['scenario']} has "
                                f"{r['trials']} trials over {r['seeds']} seeds, not as many "
                                f"per seed (at most {MAX_TRIALS:,})")
        for seed, pct in per_seed(r["per_seed"], name).items():
            if seed != UNTAGGED and not re.fullmatch(r"\d{1,9}", seed):
                raise AnalysisError(f"{name}: per_seed names seed {seed[:20]!r}, not a number")
            k = pct * n / 100
            if abs(k - round(k)) > 0.01:
                raise AnalysisError(f"{name}: {pct}% of {int(n)} trials ({r['model']}, seed "
                                    f"{seed}) is not a count of successes")
            model = r["model"] if seed == UNTAGGED else seeded_name(r["model"], int(seed))
            out += [{"task": r["task"], "scenario": r["scenario"], "model": model, "trial": i,
                     "success": i < round(k), "split": "test"} for i in range(int(n))]
    return pd.DataFrame(out)


def read_episodes(path: Path, table: pd.DataFrame, name: str = EPISODES_FILE) -> pd.DataFrame:
    """An exported run's episodes.csv (an untrusted file), checked: EPISODE_COLUMNS, at most
    MAX_EPISODES_BYTES, seeds that are numbers, success and partial true / false, each model a
    training seed's arm or the expert, and the same count of trials and of successes in every
    cell as `table` (the run's seeds.csv) holds. Returns its rows as test rows."""
    if Path(path).stat().st_size > MAX_EPISODES_BYTES:
        raise AnalysisError(f"{name}: larger than {MAX_EPISODES_BYTES:,} bytes")
    df = checked_csv(path, EPISODE_COLUMNS, ("seed",), name)
    models = df["model"].astype(str)
    if not (df["success"].dtype == bool and df["partial"].dtype == bool):
        raise AnalysisError(f"{name}: success and partial must be True or False in every row")
    if not (models.str.fullmatch(SEED_TAG.pattern) | (models == EXPERT)).all():
        raise AnalysisError(f"{name}: every model must be <arm>@seed<N> or {EXPERT}")
    cell = ["task", "scenario", "model"]
    counts = _episodes(table, name).groupby(cell)["success"].agg(["size", "sum"])
    held = df.groupby(cell)["success"].agg(["size", "sum"])
    if not held.index.isin(counts.index).all() or not held.reindex(counts.index).fillna(
            -1).astype(int).equals(counts.astype(int)):
        raise AnalysisError(f"{name}: its cells, trials or successes differ from the run's "
                            f"{FILE}")
    df = df.assign(split="test")
    avg = table[table["metric"] == "simpler_avg_all"]
    if len(avg):  # the partial successes, against the run's own Avg-All per seed
        mine = seed_summary(df, metrics=("simpler_avg_all",)).set_index("model")["per_seed"]
        for model, text in zip(avg["model"], avg["per_seed"], strict=True):
            theirs, got = per_seed(text, name), per_seed(mine.get(model, "{}"), name)
            if theirs.keys() != got.keys() or any(abs(theirs[k] - got[k]) > 0.01
                                                  for k in theirs):
                raise AnalysisError(f"{name}: its partial successes differ from the run's "
                                    f"SIMPLER Avg-All of {model}")
    return df


def _part_episodes(folder: Path, table: pd.DataFrame, exported: bool) -> pd.DataFrame:
    """The test outcomes of one part: its episodes.csv where `exported` (every part holds
    one), else what its seeds.csv's cells stand for."""
    if exported:
        return read_episodes(folder / EPISODES_FILE, table, f"{folder.name}/{EPISODES_FILE}")
    return _episodes(table, f"{folder.name}/{FILE}")


def _pooled_paired(tables: list[pd.DataFrame]) -> pd.DataFrame:
    """Every part's per-seed McNemar rows, then per scope and pair of arms the pooled test of
    all of them (their discordant counts summed)."""
    rows = pd.concat(tables, ignore_index=True)
    rows = rows[rows["train_seed"] != "pooled"]
    out = []
    for (episodes, a, b), g in rows.groupby(["episodes", "a", "b"], sort=False):
        per_seed = {int(t.train_seed): McNemar(int(t.pairs), int(t.a_only), int(t.b_only),
                                               float(t.pvalue), bool(t.exact))
                    for t in g.sort_values("train_seed", key=lambda s: s.astype(int))
                    .itertuples()}
        pooled = mcnemar_counts(sum(t.a_only for t in per_seed.values()),
                                sum(t.b_only for t in per_seed.values()),
                                sum(t.pairs for t in per_seed.values()))
        out += paired_rows(PairedTest(per_seed, pooled), episodes, a, b)
    return pd.DataFrame(out, columns=list(PAIRED_COLUMNS))


def pool_runs(folders: list[Path]) -> tuple[dict, pd.DataFrame, pd.DataFrame,
                                           pd.DataFrame | None]:
    """(seeds.json, seeds.csv, paired.csv, episodes.csv) of exported seed runs of one recipe
    (RECIPE) with disjoint training seeds, as one run: the across-seed rows recomputed
    (`tables.seed_summary`) from every part's test episodes, every part's per-seed McNemar with
    the pooled test over all of them. Where every part holds its episodes.csv, all the seed
    table's metrics are pooled from those, and their union is the pooled episodes.csv;
    otherwise POOLED_METRICS from the outcomes each part's per-cell rows stand for (SIMPLER
    Avg-All needs the partial successes: POOL_NOTE) and no episodes.csv. AnalysisError, before
    anything is written, where the runs differ in their recipe or in their data (DATA, where
    recorded), share a training seed, or hold a grounding table. With --shared-stage1 each
    part's seeds share that part's Stage 1 (its digests are kept in stage1_sha256)."""
    if len(folders) < 2:
        raise AnalysisError("pooling needs at least two exported seed runs")
    runs = {f.name: read_run(f / RUN_FILE, f"{f.name}/{RUN_FILE}") for f in folders}
    if len(runs) < len(folders):
        raise AnalysisError("two of the runs to pool have one folder name")
    first_name, first = next(iter(runs.items()))
    seen: dict[int, str] = {}
    for folder, (name, run) in zip(folders, runs.items(), strict=True):
        differ = [k for k in RECIPE if run[k] != first[k]]
        if differ:
            raise AnalysisError(f"{name} and {first_name} differ in {', '.join(differ)}: only "
                                "runs of one recipe pool")
        if run["grounding"] or (folder / GROUNDING_FILE).is_file():
            raise AnalysisError(f"{name}: a run with --grounding does not pool (its grounding "
                                "table is not pooled)")
        for seed in run["train_seeds"]:
            if seed in seen:
                raise AnalysisError(f"{name} and {seen[seed]} both hold training seed {seed}")
            seen[seed] = name
    data = {}
    for key in DATA:  # where the parts record it, one value
        values = {run[key] for run in runs.values() if run[key] is not None}
        if len(values) > 1:
            raise AnalysisError(f"the runs differ in {key} ({', '.join(map(str, values))}): "
                                "only runs of one recipe on one data pool")
        data[key] = next(iter(values), None)
    tables = [read_seeds(f / FILE, f"{f.name}/{FILE}") for f in folders]
    exported = all((f / EPISODES_FILE).is_file() for f in folders)
    episodes = []
    for i, (folder, df) in enumerate(zip(folders, tables, strict=True)):
        rows = _part_episodes(folder, df, exported)
        # the expert ran the same test episodes in every part: counted once
        episodes.append(rows if i == 0 else rows[rows["model"].str.contains("@seed")])
    union = pd.concat(episodes, ignore_index=True)
    # with every episode, seeds.csv's own metrics; from the tables, those they can rebuild
    summary = seed_summary(union) if exported else seed_summary(union, metrics=POOLED_METRICS)
    paired = _pooled_paired([read_paired(f / PAIRED_FILE, f"{f.name}/{PAIRED_FILE}")
                             for f in folders])
    pooled_from = {}
    for name, run in runs.items():  # a part that was itself pooled lists its own parts
        pooled_from |= run["pooled_from"] or {name: run["train_seeds"]}
    run = {**{k: first[k] for k in RECIPE}, **data, "grounding": False,
           "train_seeds": sorted(seen),
           "stage1_trained_steps": [t for r in runs.values() for t in r["stage1_trained_steps"]],
           "stage1_sha256": sorted({h for r in runs.values() for h in r["stage1_sha256"]}),
           "pooled_from": pooled_from}
    return run, summary, paired, union[list(EPISODE_COLUMNS)] if exported else None


def add_part(target: Path, part: Path) -> dict:
    """Pool the exported seed run in `part` into the exported run `target` (a run folder of
    comparisons/seeds/): `target` then holds the pooled seeds.csv, paired.csv and seeds.json,
    and keeps each part's own tables in target/parts/<name>/ (`target`'s first tables as
    parts/<target's name>/; a part of `part`'s name is replaced). Returns the pooled run."""
    parts_dir = target / PARTS_DIR
    if not (target / RUN_FILE).is_file():
        raise AnalysisError(f"no exported seed run in {target} (its {RUN_FILE})")
    existing = sorted(p for p in parts_dir.iterdir() if p.is_dir()) if parts_dir.is_dir() \
        else [target]
    run, summary, paired, episodes = pool_runs([p for p in existing if p.name != part.name]
                                               + [part])
    if not parts_dir.is_dir():  # the first pooling: target's own tables become a part
        first = parts_dir / target.name
        first.mkdir(parents=True)
        for name in (*SEED_TABLES, EPISODES_FILE, RUN_FILE):
            if (target / name).is_file():
                shutil.move(target / name, first / name)
    shutil.rmtree(parts_dir / part.name, ignore_errors=True)
    shutil.copytree(part, parts_dir / part.name)
    summary.to_csv(target / FILE, index=False)
    paired.to_csv(target / PAIRED_FILE, index=False)
    (target / EPISODES_FILE).unlink(missing_ok=True)
    if episodes is not None:
        episodes.to_csv(target / EPISODES_FILE, index=False)
    (target / RUN_FILE).write_text(json.dumps(run, indent=1))
    return run


# ----------------------------------------------------------------------------- grounding
GROUNDING_FILE = GROUNDING_TABLE  # beside seeds.csv where the run had --grounding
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
            _bar_with_seeds(ax, x, r[f"{share}_pct"], r[f"{share}_low"], r[f"{share}_high"],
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
            spread = f", seeds {min(seeds):.0f}–{max(seeds):.0f}" if len(seeds) > 1 else ""
            cells.append(f"{_arm_label(model)} {r[f'{share}_pct']:.0f}% [{r[f'{share}_low']:.0f}, "
                         f"{r[f'{share}_high']:.0f}]{spread}")
        text = f"{title[0].upper()}{title[1:]}: " + "; ".join(cells)
        for a, b in ARM_PAIRS:
            if a in shown and b in shown:
                ahead = _ahead(shown, a, b)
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
