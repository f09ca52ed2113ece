"""The data-efficiency table: reading and checking its CSV, percent and Wilson bounds (per
scenario and pooled), the figure and the computed sentences."""

from __future__ import annotations

import pandas as pd
import pytest

from tap_core.errors import AnalysisError
from tap_core.evaluation.tables import wilson
from tap_core.evaluation.tables.splits import select_split
from tap_core.experiment import SCALES
from tap_core.experiment.comparisons import default_point, efficiency_table
from tap_core.scaling import data_efficiency as de
from tap_core.store import read_results
from tap_core.workspace import FIXTURES


def comparison(tmp_path, rows=None):
    """A CSV as experiment.data_efficiency writes it: 2 models x 2 demo counts x 2 scenarios
    of one task, 20 trials each."""
    if rows is None:
        rows = [(d, m, "push_pumpkin_left", sc, k / 20, 20)
                for d, m, ks in ((25, "tap_stage2", (10, 2)), (25, "standard_bc", (8, 0)),
                                 (200, "tap_stage2", (20, 4)), (200, "standard_bc", (20, 6)))
                for sc, k in zip(("standard", "viewpoint"), ks, strict=True)]
    path = tmp_path / "data_efficiency.csv"
    pd.DataFrame(rows, columns=list(de.COLUMNS)).to_csv(path, index=False)
    return path


def test_percent_table_pools_the_scenarios_episode_by_episode(tmp_path):
    table = de.percent_table(de.read_data_efficiency(comparison(tmp_path)))
    row = table[(table.demos == 25) & (table.model == "tap_stage2")
                & (table.scenario == "standard")].iloc[0]
    assert (row.success, row["count"]) == (50.0, 20) and (row.lo, row.hi) == wilson(10, 20)
    pooled = table[(table.demos == 200) & (table.model == "standard_bc")
                   & (table.scenario == de.ALL_SCENARIOS)].iloc[0]
    assert (pooled.successes, pooled["count"]) == (26, 40) and pooled.success == 65.0
    assert (pooled.lo, pooled.hi) == wilson(26, 40)
    assert len(table) == 2 * 2 * 3  # models x demos x (2 scenarios + pooled)


def test_figure_and_sentences(tmp_path):
    df = de.read_data_efficiency(comparison(tmp_path))
    fig = de.data_efficiency_figure(df)
    (ax,) = fig.axes
    assert len(ax.lines) == 4  # 2 models x (standard, five-scenario mean)
    assert [t.get_text() for t in ax.get_xticklabels()] == ["25", "200"]
    lines = de.describe(df)
    assert ("push_pumpkin_left, standard: TAP above BC at 1 of 2 demo counts; TAP vs BC % by "
            "demos: 25: 50 vs 40, 200: 100 vs 100") in lines
    assert ("push_pumpkin_left, viewpoint: TAP above BC at 1 of 2 demo counts; TAP vs BC % by "
            "demos: 25: 10 vs 0, 200: 20 vs 30") in lines


def test_bad_comparison_files_are_refused_by_name(tmp_path):
    ok = [(25, "tap_stage2", "t", "standard", 0.5, 20)]
    with pytest.raises(AnalysisError, match=r"missing column\(s\) \['count'\]"):
        pd.DataFrame([r[:5] for r in ok], columns=list(de.COLUMNS[:5])).to_csv(
            tmp_path / "x.csv", index=False)
        de.read_data_efficiency(tmp_path / "x.csv")
    with pytest.raises(AnalysisError, match=r"mean is a success fraction"):
        de.read_data_efficiency(comparison(tmp_path, [(*ok[0][:4], 50.0, 20)]))
    with pytest.raises(AnalysisError, match="demos must be > 0"):
        de.read_data_efficiency(comparison(tmp_path, [(0, *ok[0][1:])]))
    with pytest.raises(AnalysisError, match="column 'mean' must be numbers"):
        de.read_data_efficiency(comparison(tmp_path, [(*ok[0][:4], "half", 20)]))
    with pytest.raises(AnalysisError, match="same scenarios"):
        de.read_data_efficiency(comparison(tmp_path, [*ok, (50, "tap_stage2", "t", "viewpoint",
                                                            0.1, 20)]))
    with pytest.raises(AnalysisError, match="no rows"):
        de.read_data_efficiency(",".join(de.COLUMNS).encode() + b"\n")
    with pytest.raises(AnalysisError, match="cannot read the CSV"):
        de.read_data_efficiency(tmp_path / "missing.csv")


def test_the_default_point_is_the_fixture_stores_own_test_rows():
    """The curve's 200-demo point is the default run itself: the store the README reads."""
    demos = SCALES["default"].real_world_demos
    csv = de.read_data_efficiency(FIXTURES / "comparisons" / de.FILE)
    store = select_split(read_results(f"sqlite:///{FIXTURES / 'results.db'}"), "test")
    point = efficiency_table(default_point(store, demos))
    got = csv[csv["demos"] == demos].sort_values(["model", "task", "scenario"])
    want = point.sort_values(["model", "task", "scenario"])
    assert len(got) == 20
    assert got["count"].tolist() == want["count"].tolist()
    assert got["mean"].to_numpy() == pytest.approx(want["mean"].to_numpy(), abs=1e-12)
