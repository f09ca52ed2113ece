"""`tap report`: our evaluation tables beside the paper's, as Markdown (for the README)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from tap_core.analysis.evaluate import PAPER_SCENARIOS, real_world_table, simpler_table
from tap_core.analysis.labels import LabelStore
from tap_core.workspace import FIXTURES

PAPER_SCENARIO_NAMES = dict(zip(PAPER_SCENARIOS, (
    "standard", "initial_state_perturbation", "visual_distractors", "background_texture_shift",
    "viewpoint_variation"), strict=True))
PAPER_TASK_NAMES = {"put_carrot_on_plate": "carrot_on_plate",
                    "push_pumpkin_left": "push_pumpkin_left"}
MODEL_COLUMNS = {"tap_stage2": "tap", "standard_bc": "from_scratch"}


def real_world_markdown(df: pd.DataFrame, paper_dir: Path) -> str:
    """Success per task and scenario: ours (with Wilson 95% and n) beside the paper's."""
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
    """The SIMPLER layout: ours (Partial / Entire per task, averages) and the paper's rows."""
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


def failure_split(df: pd.DataFrame) -> str:
    """Automatic suggestions over the failures, by model (the paper: ~25% execution)."""
    fails = df[~df["success"].astype(bool) & (df["model"] != "expert")]
    if fails.empty:
        return "No failures."
    table = pd.crosstab(fails["model"], fails["suggestion_category"].fillna("none"))
    return table.to_string()


def _cmd(args: argparse.Namespace) -> int:
    df = LabelStore(args.store).results()
    paper = Path(args.paper)
    print("### Real-world protocol\n\n" + real_world_markdown(df, paper))
    print("\n### SIMPLER layout\n\n" + simpler_markdown(df, paper))
    print("\n### Automatic failure suggestions (counts)\n\n```\n" + failure_split(df) + "\n```")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="our evaluation tables beside the paper's (Markdown)")
    p.add_argument("--store", default=f"sqlite:///{FIXTURES / 'results.db'}")
    p.add_argument("--paper", default=str(FIXTURES / "paper"), help="folder of the paper CSVs")
    p.set_defaults(func=_cmd)
