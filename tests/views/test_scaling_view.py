"""tap_core.views.scaling: the Scaling page's files, figures and reference lines."""

from __future__ import annotations

import pandas as pd
import pytest
from matplotlib.figure import Figure

from tap_core.scaling import pooling, seed_files
from tap_core.views import scaling as views


def test_the_papers_sweep_is_read_against_its_main_tables_standard_bc():
    sweep, main = views.paper_sweep()
    assert len(sweep) and views.main_reference(main, "avg_all") == 23.15
    assert views.main_reference(main, "no_such_metric") is None
    assert views.main_reference(None, "avg_all") is None
    # the paper's sweep has no Standard BC row of its own: the main table's is the line
    assert views.sweep_reference(sweep, "avg_all", 23.15) == (
        23.15, "Standard BC (paper main table)", 23.15)


def test_a_sweep_with_its_own_standard_bc_row_is_read_against_that_row():
    sweep, _ = views.paper_sweep()
    own = pd.concat([sweep, sweep.iloc[[0]].assign(stage1_steps_k=0.0, avg_all=40.0)])
    reference, label, line = views.sweep_reference(own, "avg_all", 23.15)
    assert reference == 40.0 and label.startswith("its Standard BC row at Stage 2 ")
    assert line is None  # the convergence plot draws the sweep's own row, not the paper's


def test_the_interval_table_has_the_budgets_the_metric_and_its_bounds():
    sweep, _ = views.paper_sweep()
    assert views.interval_columns(sweep, "avg_all") == [
        "stage1_steps_k", "stage2_steps_k", "avg_all", "avg_all_lo", "avg_all_hi"]
    counted = sweep.assign(episodes=10)
    assert views.interval_columns(counted, "avg_all")[-1] == "episodes"


def test_metric_options_list_each_metric_once_in_order():
    sweep, _ = views.paper_sweep()
    spoon = sweep[["stage1_steps_k", "stage2_steps_k", "spoon_partial", "spoon_entire",
                   "avg_partial", "avg_entire", "avg_all"]]
    carrot = sweep[["stage1_steps_k", "stage2_steps_k", "carrot_partial", "carrot_entire",
                    "avg_partial", "avg_entire", "avg_all"]]
    assert views.metric_options([spoon, carrot]) == [
        "spoon_partial", "spoon_entire", "avg_partial", "avg_entire", "avg_all",
        "carrot_partial", "carrot_entire"]


@pytest.mark.parametrize("kind", ["heatmap", "convergence"])
def test_each_sweep_figure_kind_draws_a_figure(kind):
    sweep, _ = views.paper_sweep()
    fig = views.figure(sweep, kind, "avg_all", 23.15)
    assert isinstance(fig, Figure) and fig.axes


def test_the_comparison_files_are_found_where_the_experiment_exports_them(tmp_path):
    assert views.comparison_file(tmp_path, "data_efficiency.csv") == (
        tmp_path / "comparisons" / "data_efficiency.csv")
    run = tmp_path / "comparisons" / "seeds" / "run1"
    assert views.comparison_file(tmp_path, seed_files.FILE, run) == run / seed_files.FILE
    run.mkdir(parents=True)
    assert views.run_note(run / seed_files.FILE) is None and not views.has_grounding(run)
    (run / seed_files.RUN_FILE).write_text("{}")
    (run / seed_files.GROUNDING_FILE).write_text("")
    assert views.run_note(run / seed_files.FILE) == run / seed_files.RUN_FILE
    assert views.has_grounding(run)
    assert views.pooled_part_names(run) == []
    for name in ("b", "a"):
        (run / pooling.PARTS_DIR / name).mkdir(parents=True)
    (run / pooling.PARTS_DIR / "not_a_part.txt").write_text("")
    assert [p.name for p in views.pooled_part_names(run)] == ["a", "b"]
