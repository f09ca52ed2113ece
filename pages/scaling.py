"""Scaling analysis: the paper's Stage 1 x Stage 2 sweep beside the project's own sweep, and
the experiment's data-efficiency (TAP and BC by demos per task) and Stage 1 scale (TAP by
task-agnostic episodes) comparisons."""

from functools import partial

import pandas as pd
import streamlit as st

from tap_core.plotting import FORMATS, figure_bytes
from tap_core.scaling import data_efficiency, demo_curve, grounding, seed_files, seeds, stage1_scale
from tap_core.scaling.table import (
    ScalingConfig,
    describe,
    find_sweeps,
    has_intervals,
    metric_columns,
    metric_label,
    read_sweep,
    summarize,
)
from tap_core.views import scaling as views
from tap_core.workspace import workspace_dir
from workbench.ui import shows_errors

COMPARISONS = data_efficiency.COMPARISONS_DIR  # where the experiment's comparisons are


@st.cache_data(show_spinner=False)
def figure(df: pd.DataFrame, kind: str, metric: str, reference: float | None, fmt: str) -> bytes:
    """One figure of one sweep as bytes (cached: the page reruns on every widget change)."""
    return figure_bytes(views.figure(df, kind, metric, reference), fmt)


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
    reference, ref_label, line = views.sweep_reference(df, metric, paper_ref)
    show_figure(key, df, "heatmap", metric, None)
    show_figure(key, df, "convergence", metric, line)
    if has_intervals(df, metric):
        with st.expander("Per-cell Wilson 95% intervals and trial counts"):
            st.dataframe(df[views.interval_columns(df, metric)], hide_index=True,
                         width="stretch")
    summary = summarize(df, ScalingConfig(metric=metric), reference=reference)
    st.markdown("**What the sweep says, computed**")
    st.markdown("\n".join(f"- {line}" for line in describe(summary, ref_label)))


st.title("Scaling analysis")
st.caption(
    "Does the Stage 1 (inverse dynamics) budget set the ceiling that Stage 2 (behaviour "
    "cloning) converges to? The paper's Stage 1 x Stage 2 sweep beside the project's own."
)

with shows_errors() as shown:
    paper, paper_main = views.paper_sweep()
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

options = views.metric_options(df for _, _, df, _ in sweeps)
metric = st.selectbox(
    "Metric",
    options,
    index=options.index("avg_all"),
    format_func=metric_label,
    key="metric",
)

for column, (key, title, df, main_row) in zip(st.columns(len(sweeps)), sweeps, strict=True):
    with column:
        show_sweep(key, title, df, metric, views.main_reference(main_row, metric))


def comparison_section(title: str | None, file: str, what: str, command: str, read,
                       caption: str, kind: str, sentences, table, table_label: str,
                       run_note=None, folder=None) -> None:
    """One of the experiment's comparisons, read from `folder` (default: the workspace's
    comparisons/ folder): its figure, the computed sentences and the numbers, or how to make
    it when it is missing; under a header of its own unless `title` is None."""
    if title is not None:
        st.divider()
        st.header(title)
    path = views.comparison_file(workspace_dir(), file, folder)
    if not path.is_file():
        st.info(f"No {what} in the workspace (`{COMPARISONS}/{file}`). Run `{command}`, or copy "
                f"the run's `{file}` into the workspace's `{COMPARISONS}/` folder.")
        return
    with shows_errors() as shown:
        df = read(path)
    if shown.failed:
        return
    st.caption(caption)
    note = views.run_note(path) if run_note else None
    if note is not None:
        with shows_errors(show=st.warning):
            st.caption(run_note(note))
    show_figure(kind.replace("_", "-") + (f"-{path.parent.name}" if folder else ""), df, kind,
                "success", None)
    st.markdown("**What the comparison says, computed**")
    st.markdown("\n".join(f"- {line}" for line in sentences(df)))
    with st.expander(table_label):
        st.dataframe(table(df), hide_index=True, width="stretch")


def seed_section() -> None:
    """The training-seed comparisons (`seed_files.find_runs`): with two runs or more, each arm's
    across-seed five-scenario average against demos per task; then one run, picked, in full."""
    st.divider()
    st.header("Training seeds: each arm trained several times")
    command = ("tap experiment --scale scarce --out runs/NAME --train-seeds 0 1 2 --phi-only "
               "--export-fixtures DIR")
    runs = views.seed_runs(workspace_dir())
    if not runs:
        st.info(f"No comparison over training seeds in the workspace "
                f"(`{COMPARISONS}/{seed_files.RUNS_DIR}/<run>/{seed_files.FILE}`). Run `{command}`.")
        return
    if len(runs) > 1:
        st.subheader("Across demo counts")
        with shows_errors(show=st.warning) as shown:
            curve = demo_curve.demo_curve(runs)
        if not shown.failed:
            st.caption("Each run's five-scenario average per real-world task, by its demos per "
                       "task (steps in proportion, as in the data-efficiency comparison). Error "
                       "bars: the across-seed mean's hierarchical 95% interval; dots: seeds.")
            show_figure("seed-curve", curve, "seed_curve", "success", None)
            st.markdown("\n".join(f"- {line}" for line in demo_curve.describe_curve(curve)))
    chosen = st.selectbox("Seed run", runs, format_func=seed_files.run_label, key="seed_run")
    comparison_section(
        None, seed_files.FILE, "comparison over training seeds", command, seed_files.read_seeds,
        "Each arm trained once per training seed, each seed's checkpoint chosen on val seeds, "
        "all tested on the same test seeds. Dots: one per seed; bars: the across-seed mean "
        "with a 95% interval that resamples seeds, then trials within each seed.",
        "seeds", seeds.describe, seeds.percent_table, "Every metric, arm and seed",
        seed_files.describe_run, folder=chosen)
    for part in views.pooled_part_names(chosen):  # a pooled run (--pool-with): its parts
        with st.expander(f"Pooled part {part.name}: its own table"), shows_errors():
            said, table = views.pooled_part(part)
            st.caption(said)
            st.dataframe(table, hide_index=True, width="stretch")
    if views.has_grounding(chosen):  # a run with --grounding
        st.subheader("Grounding: the shared table, where only the instruction names the target")
        comparison_section(
            None, seed_files.GROUNDING_FILE, "grounding table", command + " --grounding",
            grounding.read_grounding,
            "Trained with demos on the shared table too (every object of both tasks on one "
            "table), tested there on test seeds: the share of episodes whose first move and "
            "whose lowest point are nearest the object the instruction names. Bars: the "
            "across-seed share with its 95% interval (seeds, then episodes); dots: seeds; "
            "grey: the scripted expert, which checks the measure.",
            "grounding", grounding.describe_grounding, grounding.grounding_percent_table,
            "Every arm and task", folder=chosen)


comparison_section(
    "Data efficiency: TAP and Standard BC by demos per task", data_efficiency.FILE,
    "data-efficiency comparison",
    "tap experiment --scale default --out runs/NAME --compare data_efficiency --demos 25 50 "
    "100 --export-fixtures DIR", data_efficiency.read_data_efficiency,
    "Both policies trained on the first K demos of each real-world task with steps in "
    "proportion, each checkpoint chosen on val seeds, then the real-world protocol on test "
    "seeds. Bands: Wilson 95%, over trials of one training run per point (1 seed).",
    "data_efficiency", data_efficiency.describe, data_efficiency.percent_table,
    "Success % per demos, model, task and scenario")
comparison_section(
    "Stage 1 scale: TAP by task-agnostic episodes", stage1_scale.FILE, "Stage 1 scale comparison",
    "tap experiment --scale default --out runs/NAME --compare stage1_scale --export-fixtures "
    "DIR", stage1_scale.read_stage1_scale,
    "Stage 1 on nested shares of the play and task-irrelevant episodes, Stage 2 from each with "
    "the default's steps, checkpoints chosen on val seeds, the SIMPLER four on test seeds; "
    "beside the paper's TAP-8k / 14k / 20k. Bands: Wilson 95%, the four tasks' trials pooled, "
    "one training run per point (1 seed).",
    "stage1_scale", lambda df: stage1_scale.describe(df, views.paper_stage1_rows()),
    lambda df: df, "The table, the paper's SIMPLER layout")
seed_section()
