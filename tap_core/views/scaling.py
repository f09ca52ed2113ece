"""What the Scaling page shows, computed: the paper's sweep and main table (bundled in
fixtures/paper), each figure kind of a sweep or a comparison, the reference line a sweep is
read against, the experiment's comparison files in the workspace and a seed run's parts."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import pandas as pd
from matplotlib.figure import Figure

from tap_core.scaling import (
    data_efficiency,
    demo_curve,
    grounding,
    pooling,
    seed_files,
    seeds,
    stage1_scale,
)
from tap_core.scaling.figures import convergence_figure, heatmap_figure
from tap_core.scaling.table import (
    STAGE1,
    STAGE2,
    TRIAL_COLUMNS,
    load_reference,
    metric_columns,
    own_reference,
    read_sweep,
)
from tap_core.workspace import FIXTURES

PAPER_DIR = FIXTURES / "paper"
PAPER_SWEEP = PAPER_DIR / "tap_appendix_scaling_sweep.csv"
PAPER_MAIN = PAPER_DIR / "tap_simpler_main_results.csv"
PAPER_BC = "Standard BC (paper main table)"  # what the paper's reference line is


def paper_sweep() -> tuple[pd.DataFrame, pd.Series]:
    """The paper's appendix sweep and its main table's Standard BC row."""
    return (read_sweep(PAPER_SWEEP, name="paper appendix sweep"),
            load_reference(PAPER_MAIN, "Standard BC"))


def paper_stage1_rows() -> pd.DataFrame:
    """The paper's TAP-8k / 14k / 20k rows, beside which the Stage 1 scale comparison reads."""
    return stage1_scale.paper_rows(pd.read_csv(PAPER_MAIN))


def figure(df: pd.DataFrame, kind: str, metric: str, reference: float | None) -> Figure:
    """One figure of a sweep ('heatmap', 'convergence') or a comparison ('data_efficiency',
    'stage1_scale', 'seeds', 'seed_curve', 'grounding')."""
    if kind == "heatmap":
        return heatmap_figure(df, metric)
    drawn = {"data_efficiency": data_efficiency.data_efficiency_figure,
             "stage1_scale": lambda d: stage1_scale.stage1_scale_figure(d, paper_stage1_rows()),
             "seeds": seeds.seeds_figure, "seed_curve": demo_curve.demo_curve_figure,
             "grounding": grounding.grounding_figure}
    if kind in drawn:
        return drawn[kind](df)
    return convergence_figure(df, metric, reference=reference)


def metric_options(sweeps: Iterable[pd.DataFrame]) -> list[str]:
    """Every metric column of the sweeps shown, each once, in their order."""
    return list(dict.fromkeys(m for df in sweeps for m in metric_columns(df)))


def main_reference(main_row: pd.Series | None, metric: str) -> float | None:
    """The main table's value of `metric`, when the sweep has a main table that holds it."""
    return float(main_row[metric]) if main_row is not None and metric in main_row else None


def sweep_reference(df: pd.DataFrame, metric: str, paper_ref: float | None
                    ) -> tuple[float | None, str, float | None]:
    """(the reference the sweep is read against, its label, the line its convergence plot
    draws): the sweep's own Standard BC row where it has one, else the paper's."""
    own = own_reference(df, metric)
    if own is None:
        return paper_ref, PAPER_BC, paper_ref
    return own[0], f"its Standard BC row at Stage 2 {own[1]:g}k", None


def interval_columns(df: pd.DataFrame, metric: str) -> list[str]:
    """The per-cell interval table's columns: the budgets, the metric, its bounds, trials."""
    cols = [STAGE1, STAGE2, metric, f"{metric}_lo", f"{metric}_hi"]
    return cols + [c for c in TRIAL_COLUMNS if c in df.columns]


def comparison_file(root: Path, file: str, folder: Path | None = None) -> Path:
    """Where a comparison's file is: in `folder`, else the workspace's comparisons/ folder."""
    return (folder or Path(root) / data_efficiency.COMPARISONS_DIR) / file


def run_note(path: Path) -> Path | None:
    """The run file beside a comparison's file, when there is one."""
    note = path.with_name(seed_files.RUN_FILE)
    return note if note.is_file() else None


def seed_runs(root: Path) -> list[Path]:
    """The workspace's exported runs over training seeds."""
    return seed_files.find_runs(Path(root) / data_efficiency.COMPARISONS_DIR)


def pooled_part_names(run: Path) -> list[Path]:
    """The part folders of a pooled run, in name order (none for a run that pooled none)."""
    return sorted(p for p in (run / pooling.PARTS_DIR).glob("*") if p.is_dir())


def pooled_part(part: Path) -> tuple[str, pd.DataFrame]:
    """(what a pooled run's part was run on, its own table in percent)."""
    return (seed_files.describe_run(part / seed_files.RUN_FILE, f"{part.name}/{seed_files.RUN_FILE}"),
            seeds.percent_table(seed_files.read_seeds(part / seed_files.FILE, part.name)))


def has_grounding(run: Path) -> bool:
    """Whether a seed run was made with --grounding (its grounding table is beside it)."""
    return (run / seed_files.GROUNDING_FILE).is_file()
