"""The Stage 1 scale table: written as `experiment.stage1_scale` writes it (simpler_table plus
the share columns), read and checked, its pooled Wilson intervals, figure and sentences."""

from __future__ import annotations

import pandas as pd
import pytest

from tap_core.errors import AnalysisError
from tap_core.evaluation.protocol import SIMPLER_TASKS
from tap_core.evaluation.tables import simpler_table, wilson
from tap_core.scaling import stage1_scale as s1
from tap_core.workspace import FIXTURES

# model -> (share, episodes, entire successes per task of 8 trials); partial = entire + 2
MODELS = {"standard_bc": (0.0, 0, (2, 1, 0, 0)), "tap_stage2_s40": (0.4, 700, (1, 1, 1, 0)),
          "tap_stage2_s70": (0.7, 1200, (3, 1, 1, 0)), "tap_stage2": (1.0, 1760, (2, 2, 2, 1))}


def comparison(tmp_path, models=MODELS):
    rows = [{"model": m, "task": task, "scenario": "standard", "split": "test",
             "success": t < k, "partial": t < k + 2}
            for m, (_, _, ks) in models.items() for task, k in zip(SIMPLER_TASKS, ks, strict=True)
            for t in range(8)]
    table = simpler_table(pd.DataFrame(rows))
    table.insert(1, "stage1_share", table["model"].map({m: v[0] for m, v in models.items()}))
    table.insert(2, "stage1_episodes", table["model"].map({m: v[1] for m, v in models.items()}))
    path = tmp_path / s1.FILE
    table.to_csv(path, index=False)
    return path


def test_read_sorts_by_share_and_pools_the_tasks_for_the_intervals(tmp_path):
    df = s1.read_stage1_scale(comparison(tmp_path))
    assert list(df["stage1_share"]) == [0.0, 0.4, 0.7, 1.0]
    row = s1.with_intervals(df).set_index("model").loc["tap_stage2_s70"]
    assert row["avg_entire"] == pytest.approx(100 * 5 / 32)
    assert (row["avg_entire_lo"], row["avg_entire_hi"]) == pytest.approx(wilson(5, 32))
    assert (row["avg_partial_lo"], row["avg_partial_hi"]) == pytest.approx(wilson(13, 32))


def test_sentences_say_whether_success_rises_with_stage1_data(tmp_path):
    df = s1.read_stage1_scale(comparison(tmp_path))
    paper = s1.paper_rows(pd.read_csv(FIXTURES / "paper" / "tap_simpler_main_results.csv"))
    assert list(paper["stage1_episodes"]) == [0, 8000, 14000, 20000]
    lines = s1.describe(df, paper)
    assert lines[1].startswith("Avg-Entire: 700 episodes: 9.4, 1200 episodes: 15.6, "
                               "1760 episodes: 21.9; rises")
    assert "(Standard BC, no Stage 1: 9.4)" in lines[1]
    assert "the paper's TAP-8k / 14k / 20k: 36.5 / 44.8 / 45.8" in lines[0]
    flat = {**MODELS, "tap_stage2": (1.0, 1760, (1, 1, 1, 0))}  # 100% no better than 70%
    df = s1.read_stage1_scale(comparison(tmp_path, flat))
    assert "does not rise" in s1.describe(df)[1]
    fig = s1.stage1_scale_figure(df, paper)
    assert len(fig.axes) == 2 and fig.axes[0].get_title() == "own (test seeds)"


@pytest.mark.parametrize("change, message", [
    (lambda d: d.drop(columns="avg_all"), "missing column"),
    (lambda d: d.assign(stage1_share=1.5), "stage1_share must be in"),
    (lambda d: d.assign(avg_all=120.0), "percentages"),
    (lambda d: d.assign(trials_per_task=0), "trials_per_task"),
    (lambda d: d.assign(stage1_share=0.4), "one row per Stage 1 share"),
    (lambda d: d.iloc[:0], "no rows"),
])
def test_bad_tables_are_refused_by_name(tmp_path, change, message):
    path = comparison(tmp_path)
    change(pd.read_csv(path)).to_csv(path, index=False)
    with pytest.raises(AnalysisError, match=message):
        s1.read_stage1_scale(path, name="mine")
