"""Scaling analysis: the paper's Stage 1 x Stage 2 sweep beside the project's own sweep, and
the experiment's data-efficiency (TAP and BC by demos per task) and Stage 1 scale (TAP by
task-agnostic episodes) comparisons."""

from functools import partial

import pandas as pd
import streamlit as st

from tap_core.plotting import FORMATS, figure_bytes
from tap_core.scaling import data_efficiency as de
from tap_core.scaling import seeds as sd
from tap_core.scaling import stage1_scale as s1
from tap_core.scaling.figures import convergence_figure, heatmap_figure
from tap_core.scaling.table import (
    STAGE1,
    STAGE2,
    TRIAL_COLUMNS,
    ScalingConfig,
    describe,
    find_sweeps,
    has_intervals,
    load_reference,
    metric_columns,
    metric_label,
    own_reference,
    read_sweep,
    summarize,
)
from tap_core.workspace import FIXTURES, workspace_dir
from workbench.ui import shows_errors

PAPER_DIR = FIXTURES / "paper"
PAPER_SWEEP = PAPER_DIR / "tap_appendix_scaling_sweep.csv"
PAPER_MAIN = PAPER_DIR / "tap_simpler_main_results.csv"


@st.cache_data(show_spinner=False)
def figure(df: pd.DataFrame, kind: str, metric: str, reference: float | None, fmt: str) -> bytes:
    """One figure of one sweep as bytes (cached: the page reruns on every widget change)."""
    if kind == "heatmap":
        fig = heatmap_figure(df, metric)
    elif kind == "data_efficiency":
        fig = de.data_efficiency_figure(df)
    elif kind == "stage1_scale":
        fig = s1.stage1_scale_figure(df, s1.paper_rows(pd.read_csv(PAPER_MAIN)))
    elif kind == "seeds":
        fig = sd.seeds_figure(df)
    elif kind == "seed_curve":
        fig = sd.demo_curve_figure(df)
    elif kind == "grounding":
        fig = sd.grounding_figure(df)
    else:
        fig = convergence_figure(df, metric, reference=reference)
    return figure_bytes(fig, fmt)


def show_figure(key: str, df: pd.DataFrame, kind: str, metric: str, ref: float | None) -> None:
    """The figure as an image plus PNG / PDF / SVG downloads (PDF and SVG made on click)."""
    st.image(figure(df, kind, metric, ref, "png"))
    buttons = st.columns(len(FORMATS))
    for col, (fmt, mime) in zip(buttons, FORMATS.items(), strict=True):
        col.download_button(
            fmt.upper(),
            data=partial(figure, df, kind, metric, ref, fmt),
            file_name=f"{key}-{kind}-{metric}.{fmt}",
            mime=mime,
            key=f"{key}-{kind}-{fmt}",
            on_click="ignore",
            icon=":material/download:",
        )


def show_sweep(
    key: str, title: str, df: pd.DataFrame, metric: str, paper_ref: float | None
) -> None:
    """One sweep's column: heatmap, convergence plot, intervals and the numbers in words."""
    st.subheader(title)
    if metric not in metric_columns(df):
        st.info(f"This sweep has no column {metric!r}; pick one of its own columns.")
        return
    own = own_reference(df, metric)
    reference, ref_label = paper_ref, "Standard BC (paper main table)"
    if own is not None:
        reference, ref_label = own[0], f"its Standard BC row at Stage 2 {own[1]:g}k"
    show_figure(key, df, "heatmap", metric, None)
    show_figure(key, df, "convergence", metric, paper_ref if own is None else None)
    if has_intervals(df, metric):
        with st.expander("Per-cell Wilson 95% intervals and trial counts"):
            cols = [STAGE1, STAGE2, metric, f"{metric}_lo", f"{metric}_hi"]
            cols += [c for c in TRIAL_COLUMNS if c in df.columns]
            st.dataframe(df[cols], hide_index=True, width="stretch")
    summary = summarize(df, ScalingConfig(metric=metric), reference=reference)
    st.markdown("**What the sweep says, computed**")
    st.markdown("\n".join(f"- {line}" for line in describe(summary, ref_label)))


st.title("Scaling analysis")
st.caption(
    "Does the Stage 1 (inverse dynamics) budget set the ceiling that Stage 2 (behaviour "
    "cloning) converges to? The paper's Stage 1 x Stage 2 sweep beside the project's own."
)

with shows_errors() as shown:
    paper = read_sweep(PAPER_SWEEP, name="paper appendix sweep")
    paper_main = load_reference(PAPER_MAIN, "Standard BC")
if shown.failed:
    st.stop()

sweeps: list[tuple[str, str, pd.DataFrame, pd.Series | None]] = [
    ("paper", "Paper (appendix sweep, SIMPLER WidowX)", paper, paper_main)
]
own_files = find_sweeps(workspace_dir())
if not own_files:
    st.info(
        "No own sweep yet: nothing in the workspace's `sweeps/` folder. Run "
        "`tap sweep --stage1-steps ... --stage2-steps ... --data-play DIR --data-expert DIR "
        "--out sweeps/NAME --trials N` to make one."
    )
else:
    chosen = st.selectbox("Own sweep", own_files, format_func=lambda p: p.name, key="own_sweep")
    with shows_errors():
        sweeps.append(("own", f"Own sweep ({chosen.name})", read_sweep(chosen), None))

upload = st.file_uploader("Compare another sweep CSV (same columns)", type=["csv"])
if upload is not None:
    with shows_errors():
        sweeps.append(("upload", f"Uploaded ({upload.name})",
                       read_sweep(upload.getvalue(), name=upload.name), None))

options = list(dict.fromkeys(m for _, _, df, _ in sweeps for m in metric_columns(df)))
metric = st.selectbox(
    "Metric",
    options,
    index=options.index("avg_all"),
    format_func=metric_label,
    key="metric",
)

for column, (key, title, df, main_row) in zip(st.columns(len(sweeps)), sweeps, strict=True):
    with column:
        ref = float(main_row[metric]) if main_row is not None and metric in main_row else None
        show_sweep(key, title, df, metric, ref)


def comparison_section(title: str | None, file: str, what: str, command: str, read,
                       caption: str, kind: str, sentences, table, table_label: str,
                       run_note=None, folder=None) -> None:
    """One of the experiment's comparisons, read from `folder` (default: the workspace's
    comparisons/ folder): its figure, the computed sentences and the numbers, or how to make
    it when it is missing; under a header of its own unless `title` is None."""
    if title is not None:
        st.divider()
        st.header(title)
    path = (folder or workspace_dir() / de.COMPARISONS_DIR) / file
    if not path.is_file():
        st.info(f"No {what} in the workspace (`{de.COMPARISONS_DIR}/{file}`). Run `{command}`, "
                f"or copy the run's `{file}` into the workspace's `{de.COMPARISONS_DIR}/` "
                "folder.")
        return
    with shows_errors() as shown:
        df = read(path)
    if shown.failed:
        return
    st.caption(caption)
    note = path.with_name(sd.RUN_FILE) if run_note else None
    if note is not None and note.is_file():
        with shows_errors(show=st.warning):
            st.caption(run_note(note))
    show_figure(kind.replace("_", "-") + (f"-{path.parent.name}" if folder else ""), df, kind,
                "success", None)
    st.markdown("**What the comparison says, computed**")
    st.markdown("\n".join(f"- {line}" for line in sentences(df)))
    with st.expander(table_label):
        st.dataframe(table(df), hide_index=True, width="stretch")


def seed_section() -> None:
    """The training-seed comparisons (`sd.find_runs`): with two runs or more, each arm's
    across-seed five-scenario average against demos per task; then one run, picked, in full."""
    st.divider()
    st.header("Training seeds: each arm trained several times")
    command = ("tap experiment --scale scarce --out runs/NAME --train-seeds 0 1 2 --phi-only "
               "--export-fixtures DIR")
    runs = sd.find_runs(workspace_dir() / de.COMPARISONS_DIR)
    if not runs:
        st.info(f"No comparison over training seeds in the workspace "
                f"(`{de.COMPARISONS_DIR}/{sd.RUNS_DIR}/<run>/{sd.FILE}`). Run `{command}`.")
        return
    if len(runs) > 1:
        st.subheader("Across demo counts")
        with shows_errors(show=st.warning) as shown:
            curve = sd.demo_curve(runs)
        if not shown.failed:
            st.caption("Each run's five-scenario average per real-world task, by its demos per "
                       "task (steps in proportion, as in the data-efficiency comparison). Error "
                       "bars: the across-seed mean's hierarchical 95% interval; dots: seeds.")
            show_figure("seed-curve", curve, "seed_curve", "success", None)
            st.markdown("\n".join(f"- {line}" for line in sd.describe_curve(curve)))
    chosen = st.selectbox("Seed run", runs, format_func=sd.run_label, key="seed_run")
    comparison_section(
        None, sd.FILE, "comparison over training seeds", command, sd.read_seeds,
        "Each arm trained once per training seed, each seed's checkpoint chosen on val seeds, "
        "all tested on the same test seeds. Dots: one per seed; bars: the across-seed mean "
        "with a 95% interval that resamples seeds, then trials within each seed.",
        "seeds", sd.describe, sd.percent_table, "Every metric, arm and seed", sd.describe_run,
        folder=chosen)
    parts = sorted(p for p in (chosen / sd.PARTS_DIR).glob("*") if p.is_dir())
    for part in parts:  # a pooled run (--pool-with): each exported part's own table
        with st.expander(f"Pooled part {part.name}: its own table"), shows_errors():
            st.caption(sd.describe_run(part / sd.RUN_FILE, f"{part.name}/{sd.RUN_FILE}"))
            st.dataframe(sd.percent_table(sd.read_seeds(part / sd.FILE, part.name)),
                         hide_index=True, width="stretch")
    if (chosen / sd.GROUNDING_FILE).is_file():  # a run with --grounding
        st.subheader("Grounding: the shared table, where only the instruction names the target")
        comparison_section(
            None, sd.GROUNDING_FILE, "grounding table", command + " --grounding",
            sd.read_grounding,
            "Trained with demos on the shared table too (every object of both tasks on one "
            "table), tested there on test seeds: the share of episodes whose first move and "
            "whose lowest point are nearest the object the instruction names. Bars: the "
            "across-seed share with its 95% interval (seeds, then episodes); dots: seeds; "
            "grey: the scripted expert, which checks the measure.",
            "grounding", sd.describe_grounding, sd.grounding_percent_table,
            "Every arm and task", folder=chosen)


comparison_section(
    "Data efficiency: TAP and Standard BC by demos per task", de.FILE,
    "data-efficiency comparison",
    "tap experiment --scale default --out runs/NAME --compare data_efficiency --demos 25 50 "
    "100 --export-fixtures DIR", de.read_data_efficiency,
    "Both policies trained on the first K demos of each real-world task with steps in "
    "proportion, each checkpoint chosen on val seeds, then the real-world protocol on test "
    "seeds. Bands: Wilson 95%, over trials of one training run per point (1 seed).",
    "data_efficiency", de.describe, de.percent_table,
    "Success % per demos, model, task and scenario")
comparison_section(
    "Stage 1 scale: TAP by task-agnostic episodes", s1.FILE, "Stage 1 scale comparison",
    "tap experiment --scale default --out runs/NAME --compare stage1_scale --export-fixtures "
    "DIR", s1.read_stage1_scale,
    "Stage 1 on nested shares of the play and task-irrelevant episodes, Stage 2 from each with "
    "the default's steps, checkpoints chosen on val seeds, the SIMPLER four on test seeds; "
    "beside the paper's TAP-8k / 14k / 20k. Bands: Wilson 95%, the four tasks' trials pooled, "
    "one training run per point (1 seed).",
    "stage1_scale", lambda df: s1.describe(df, s1.paper_rows(pd.read_csv(PAPER_MAIN))),
    lambda df: df, "The table, the paper's SIMPLER layout")
seed_section()
