"""Our tables beside the paper's (`fixtures/paper/`): success per real-world task and scenario
and the SIMPLER layout, as Markdown; rows of several training seeds show each arm's
across-seed mean, its interval and the per-seed values, with the arms paired."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from tap_core.evaluation.protocol import PAPER_SCENARIOS, REAL_WORLD_TASKS
from tap_core.evaluation.tables.success import real_world_table, simpler_table
from tap_core.evaluation.tables.train_seeds import (
    SEED_INTERVAL,
    UNTAGGED,
    has_train_seeds,
    mean_cell,
    paired_markdown,
    paired_tables,
    per_seed_cell,
    seed_label,
    seed_summary,
    seeds_cell,
    with_train_seeds,
)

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
        lines.append(f"| {r.task} | {r.scenario} | {r.model} | {seeds_cell(r.seeds)} | "
                     f"{mean_cell(r)} | {per_seed_cell(r)} | {paper_value} |")
    lines += ["", f"Averaged over the five scenarios (success %, each seed's mean over its "
              f"scenarios; {SEED_INTERVAL}):", "",
              "| task | model | seeds | ours | per seed | paper |", "|---|---|---|---|---|---|"]
    averages = summary[summary["metric"] == "real_world_average"]
    for _, r in averages.sort_values(["task", "model"]).iterrows():
        values = ", ".join(f"{seed_label(k if k == UNTAGGED else int(k))} {v:.1f}"
                           for k, v in json.loads(r.per_seed).items())
        lines.append(f"| {r.task} | {r.model} | {seeds_cell(r.seeds)} | {mean_cell(r, 1)} | "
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
        values = ", ".join(f"{seed_label(k if k == UNTAGGED else int(k))} {v:.1f}"
                           for k, v in json.loads(r.per_seed).items())
        lines.append(f"| ours: {model} | {seeds_cell(int(r.seeds))} | "
                     + " | ".join(f"{v:.1f}" for v in means)
                     + f" | {mean_cell(r, 1)} | {values} |")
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
