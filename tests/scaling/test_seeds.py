"""The training-seed comparison read back from seeds.csv: checks, sentences and the figure."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from tap_core.errors import AnalysisError
from tap_core.evaluation import tables
from tap_core.evaluation.grounding import grounding_table
from tap_core.evaluation.tables import (
    EPISODE_COLUMNS,
    paired_tables,
    seed_summary,
    with_train_seeds,
)
from tap_core.scaling.demo_curve import (
    CURVE_COLUMNS,
    curve_markdown,
    demo_curve,
    demo_curve_figure,
    describe_curve,
)
from tap_core.scaling.grounding import describe_grounding, grounding_figure, read_grounding
from tap_core.scaling.pooling import PARTS_DIR, POOLED_METRICS, add_part, pool_runs, read_paired
from tap_core.scaling.seed_files import (
    EPISODES_FILE,
    FILE,
    GROUNDING_FILE,
    PAIRED_FILE,
    RUN_FILE,
    RUNS_DIR,
    describe_run,
    find_runs,
    read_run,
    read_seeds,
    run_label,
)
from tap_core.scaling.seeds import describe, percent_table, seeds_figure
from tests.evaluation.test_grounding import _seeded_rows
from tests.evaluation.test_stats import seeded_store_rows


def comparison(folder: Path) -> Path:
    """seeds.csv as `tap experiment --train-seeds 0 1` writes it, from store rows of two seeds
    per arm (TAP 20 / 40 %, BC 60 / 80 % entire; every trial a partial success)."""
    path = folder / FILE
    seed_summary(seeded_store_rows()).to_csv(path, index=False)
    return path


def test_the_seed_table_reads_back_and_says_bc_is_ahead_where_the_intervals_part(tmp_path):
    df = read_seeds(comparison(tmp_path))
    lines = describe(df)
    avg_all = next(line for line in lines if line.startswith("SIMPLER Avg-All"))
    # TAP (30 + 100) / 2 = 65, BC (70 + 100) / 2 = 85 per seed pair's mean
    assert "TAP (Stage 2) 65.0%" in avg_all and "Standard BC 85.0%" in avg_all
    assert "over 2 seeds, per seed 60–70%" in avg_all
    assert "do not overlap: Standard BC is ahead" in avg_all
    assert any("five-scenario average (push_pumpkin_left)" in line for line in lines)
    fig = seeds_figure(df)
    assert len(fig.axes) == 3  # SIMPLER Avg-All and one five-scenario average per task
    shown = percent_table(df).set_index("model")["per_seed"]
    assert shown["tap_stage2"].str.fullmatch(r"s0 \d+, s1 \d+").all()
    assert (shown["expert"] == "one run 100").all()


def test_one_seed_is_marked_and_overlapping_intervals_tell_nothing_apart(tmp_path):
    df = read_seeds(comparison(tmp_path))
    one = df.assign(seeds=1, per_seed='{"0": 50.0}', ci_low=0.0, ci_high=100.0)
    line = describe(one)[0]
    assert line.count("**1 seed**") == 2 and "not told apart" in line


@pytest.mark.parametrize("change,message", [
    (lambda t: t.replace('"{""0"": 20.0', '"{""0"": ""x""'), "per_seed must map"),
    (lambda t: t.replace('"{""0"": 20.0', '"[1'), "per_seed"),
    (lambda t: t.replace(",2,", ",0,", 1), "seeds and trials"),
    (lambda t: t.replace("metric,", "metrik,", 1), "missing column"),
])
def test_a_malformed_seed_table_is_refused_with_its_reason(tmp_path, change, message):
    path = comparison(tmp_path)
    path.write_text(change(path.read_text()))
    with pytest.raises(AnalysisError, match=message):
        read_seeds(path)


def test_a_third_arm_is_paired_with_both_others_and_shown_beside_them(tmp_path):
    """--phi-only's arm: McNemar against BC and against TAP, its own dots and sentences."""
    rows = seeded_store_rows()
    tap = rows[rows.model.str.startswith("tap_stage2@")]
    phi = tap.assign(model=tap.model.str.replace("tap_stage2", "tap_phi_only"),
                     success=True)  # solves every episode: ahead of both
    df = pd.concat([rows, phi], ignore_index=True)
    paired = tables.paired_tables(df)
    assert list(dict.fromkeys(zip(paired.a, paired.b, strict=True))) == list(tables.ARM_PAIRS)
    pooled = paired[(paired.a == "tap_phi_only") & (paired.b == "tap_stage2")
                    & (paired.train_seed == "pooled") & (paired.episodes == "SIMPLER four")]
    # 4 tasks x 10 trials x 2 seeds, of which TAP solves 2 and 4 of 10 per task
    assert pooled.a_only.item() == 80 - 4 * (2 + 4) and pooled.b_only.item() == 0
    assert tables.paired_markdown(paired).count("paired on the same test episodes") == 3
    path = tmp_path / FILE
    tables.seed_summary(df).to_csv(path, index=False)
    seeds = read_seeds(path)
    line = next(x for x in describe(seeds) if x.startswith("SIMPLER Avg-All"))
    assert "TAP, Stage 1's φ only 100.0%" in line
    assert "The intervals of TAP, Stage 1's φ only and TAP (Stage 2) do not overlap: " \
           "TAP, Stage 1's φ only is ahead" in line
    assert len(seeds_figure(seeds).axes[0].get_xticks()) == 3


def seed_run_folder(comparisons: Path, name: str, demos: int, tap_gain: float = 0.0,
                    until_r2: float | None = None, grounding: bool | None = None) -> Path:
    """comparisons/seeds/<name>/ as `--export-fixtures` writes it: seeds.csv (TAP's rates
    raised by `tap_gain`), paired.csv and seeds.json at `demos` per real-world task (with
    `until_r2` a Stage 1 trained until that R², bound 40,000 steps, stopped at 12,000; with
    `grounding` its field, absent when None as in older exports)."""
    rows = seeded_store_rows()
    tap = rows.model.str.startswith("tap_stage2@")
    gained = rows.loc[tap, "trial"] < 10 * tap_gain
    rows.loc[tap, "success"] = rows.loc[tap, "success"] | gained
    rule = {"stage1_trained_steps": []} if until_r2 is None else {
        "stage1_steps": 40000, "stage1_until_r2": until_r2, "stage1_trained_steps": [12000]}
    return exported_run(comparisons, name, rows, scale=name, real_world_demos=demos,
                        stage2_steps=60 * demos, **rule,
                        **({} if grounding is None else {"grounding": grounding}))


def test_seed_runs_are_found_by_folder_and_an_older_export_beside_them(tmp_path):
    comparisons = tmp_path / "comparisons"
    a = seed_run_folder(comparisons, "b_run", 50)
    b = seed_run_folder(comparisons, "a_run", 25)
    (comparisons / RUNS_DIR / "empty").mkdir()  # no seeds.csv: not a run
    outside = seed_run_folder(tmp_path / "elsewhere", "x", 100)
    (comparisons / RUNS_DIR / "link").symlink_to(outside, target_is_directory=True)
    assert find_runs(comparisons) == [b, a]  # by name; the link out of comparisons/ skipped
    comparison(comparisons)
    assert find_runs(comparisons) == [b, a, comparisons]
    assert run_label(b) == "25 demos (a_run)" and run_label(comparisons) == "comparisons"


def test_the_curve_over_demos_holds_every_arm_at_every_run_and_says_where_tap_is_ahead(tmp_path):
    runs = [seed_run_folder(tmp_path, "few", 25), seed_run_folder(tmp_path, "more", 50, 1.0)]
    curve = demo_curve(runs)
    assert list(curve.columns) == list(CURVE_COLUMNS)
    assert set(curve.demos) == {25, 50} and set(curve.model) == {"tap_stage2", "standard_bc"}
    assert (curve.groupby(["task", "model"]).size() == 2).all()
    assert set(curve.stage2_steps) == {1500, 3000}
    tap = curve[(curve.model == "tap_stage2") & (curve.task == "push_pumpkin_left")]
    # TAP's seeds 20 / 40 % at 25 demos (BC's 60 / 80 %); at 50 every trial succeeds
    assert tap["mean"].tolist() == pytest.approx([30.0, 100.0])
    lines = describe_curve(curve)
    assert len(lines) == 4  # two tasks x two demo counts
    assert any(line.startswith("push_pumpkin_left, 25 demos") and "TAP (Stage 2) 30.0% [12.5, "
               "50.0]; Standard BC 70.0% [50.0, 87.5]" in line and "intervals overlap" in line
               for line in lines)  # the bounds touch: not told apart
    assert any(line.startswith("push_pumpkin_left, 50 demos") and "do not overlap: TAP "
               "(Stage 2) is ahead" in line for line in lines)
    fig = demo_curve_figure(curve)
    assert len(fig.axes) == 2 and [t.get_text() for t in fig.axes[0].get_xticklabels()] == [
        "25", "50"]


def test_the_curve_needs_two_runs_with_their_run_files_at_distinct_demo_counts(tmp_path):
    one = seed_run_folder(tmp_path, "one", 25)
    with pytest.raises(AnalysisError, match="at least two seed runs"):
        demo_curve([one])
    with pytest.raises(AnalysisError, match="two seed runs at 25 demos"):
        demo_curve([one, seed_run_folder(tmp_path, "two", 25)])
    three = seed_run_folder(tmp_path, "three", 50)
    (three / RUN_FILE).write_text('{"real_world_demos": "50"}')
    with pytest.raises(AnalysisError, match="three/seeds.json: needs"):
        demo_curve([one, three])


def test_a_run_with_another_stage1_recipe_is_its_own_series_on_the_curve(tmp_path):
    runs = [seed_run_folder(tmp_path, "few", 25), seed_run_folder(tmp_path, "more", 50, 1.0),
            seed_run_folder(tmp_path, "r2", 25, 0.5, until_r2=0.8)]
    assert "Stage 1 until its validation dx, dy, dz R² reached 0.8 (at most 40,000 steps; " \
        "stopped at 12,000)" in describe_run(runs[2] / RUN_FILE)
    assert "5,000 Stage 1 steps" in describe_run(runs[0] / RUN_FILE)
    curve = demo_curve(runs)
    assert set(zip(curve.demos, curve.stage1, strict=True)) == {
        (25, "Stage 1 5,000 steps"), (50, "Stage 1 5,000 steps"), (25, "Stage 1 to R² 0.8")}
    head = curve_markdown(curve).splitlines()[0]
    assert head == ("| task | arm | 25 demos (1,500 steps, Stage 1 5,000 steps) | 25 demos "
                    "(1,500 steps, Stage 1 to R² 0.8) | 50 demos (3,000 steps, Stage 1 5,000 "
                    "steps) |")
    lines = describe_curve(curve)
    assert len(lines) == 6  # two tasks x three (demos, Stage 1) points
    assert any(line.startswith("push_pumpkin_left, 25 demos, Stage 1 to R² 0.8") for line in lines)
    fig = demo_curve_figure(curve)
    labels = fig.axes[0].get_legend_handles_labels()[1]
    assert "TAP (Stage 2), Stage 1 to R² 0.8" in labels and len(labels) == 4
    # one legend below the panels, arms then recipes, none over the data
    assert all(ax.get_legend() is None for ax in fig.axes) and len(fig.legends) == 1
    assert [t.get_text() for t in fig.legends[0].get_texts()] == [
        "TAP (Stage 2)", "Standard BC", "Stage 1 5,000 steps", "Stage 1 to R² 0.8"]
    with pytest.raises(AnalysisError, match="two seed runs at 25 demos with Stage 1 to R² 0.8"):
        demo_curve(runs + [seed_run_folder(tmp_path, "r2_again", 25, until_r2=0.8)])


def test_a_run_with_a_stage1_per_seed_is_its_own_series(tmp_path):
    shared = exported_run(tmp_path, "shared", seeded_store_rows())
    own = exported_run(tmp_path, "own", seeded_store_rows(), shared_stage1=False)
    assert "a Stage 1 per seed" in describe_run(own / RUN_FILE)
    assert set(demo_curve([shared, own]).stage1) == {"Stage 1 5,000 steps",
                                                         "Stage 1 5,000 steps per seed"}
    with pytest.raises(AnalysisError, match="differ in shared_stage1"):
        pool_runs([shared, own])


def test_a_run_trained_with_shared_table_demos_is_its_own_series(tmp_path):
    runs = [seed_run_folder(tmp_path, "r2", 25, until_r2=0.8, grounding=False),
            seed_run_folder(tmp_path, "shared", 25, until_r2=0.8, grounding=True)]
    assert "per other SIMPLER task and per shared-table task)" in describe_run(
        runs[1] / RUN_FILE)
    assert "shared-table" not in describe_run(runs[0] / RUN_FILE)
    assert set(demo_curve(runs).stage1) == {"Stage 1 to R² 0.8",
                                               "Stage 1 to R² 0.8, shared-table demos"}
    bad = seed_run_folder(tmp_path, "bad", 50, grounding="yes")
    with pytest.raises(AnalysisError, match="grounding must be true or false"):
        read_run(bad / RUN_FILE)


@pytest.mark.parametrize("field, value", [("stage1_until_r2", "0.8"), ("stage1_until_r2", 1.5),
                                          ("stage1_trained_steps", [1.5]),
                                          ("stage1_trained_steps", 12000)])
def test_a_malformed_stage1_rule_in_a_run_file_is_refused(tmp_path, field, value):
    folder = seed_run_folder(tmp_path, "bad", 25, until_r2=0.8)
    run = json.loads((folder / RUN_FILE).read_text()) | {field: value}
    (folder / RUN_FILE).write_text(json.dumps(run))
    with pytest.raises(AnalysisError, match="bad.json: stage1_until_r2 must be null"):
        read_run(folder / RUN_FILE, "bad.json")


def grounding_csv(folder: Path, tap: int = 10, bc: int = 3) -> Path:
    """folder/grounding.csv as `tap experiment --grounding` writes it: 12 shared-table episodes
    per seed (3 seeds), TAP's first move and lowest point on the named object in `tap` of
    them, BC's in `bc`, the expert's in all."""
    hits = {f"{arm}@seed{s}": [True] * (k + s % 2) + [False] * (12 - k - s % 2)
            for arm, k in (("tap_stage2", tap), ("standard_bc", bc)) for s in range(3)}
    folder.mkdir(parents=True, exist_ok=True)
    grounding_table(_seeded_rows(hits | {"expert": [True] * 12})).to_csv(
        folder / GROUNDING_FILE, index=False)
    return folder / GROUNDING_FILE


def test_a_runs_grounding_table_reads_back_and_says_which_arm_goes_for_the_named_object(
        tmp_path):
    df = read_grounding(grounding_csv(tmp_path))
    assert set(df["model"]) == {"tap_stage2", "standard_bc", "expert"}
    tap = df[(df.model == "tap_stage2") & (df.task == "all")].iloc[0]
    assert tap["seeds"] == 3 and len(json.loads(tap["lowest_per_seed"])) == 3
    lines = describe_grounding(df)
    assert len(lines) == 3 and lines[1].startswith("Lowest point on the named object: TAP")
    assert "TAP (Stage 2) and Standard BC: TAP (Stage 2) is ahead" in lines[1]
    assert "expert 100% [" in lines[0]
    fig = grounding_figure(df)
    assert len(fig.axes) == 3 and [t.get_text() for t in fig.axes[0].get_xticklabels()] == [
        "TAP (Stage 2)", "Standard BC", "expert"]
    level = describe_grounding(read_grounding(grounding_csv(tmp_path / "b", 6, 6)))
    assert "TAP (Stage 2) and Standard BC: intervals overlap" in level[0]


@pytest.mark.parametrize("column, value, message", [
    ("lowest_pct", 120.0, "lowest_low <= lowest_pct <= lowest_high"),
    ("first_move_per_seed", "{\"0\": \"most\"}", "per_seed must map"),
    ("seeds", 0, "seeds and episodes must be >= 1"),
])
def test_a_malformed_grounding_table_is_refused(tmp_path, column, value, message):
    path = grounding_csv(tmp_path)
    df = pd.read_csv(path)
    df[column] = df[column].astype(object)
    df.loc[0, column] = value
    df.to_csv(path, index=False)
    with pytest.raises(AnalysisError, match=message):
        read_grounding(path)


# ----------------------------------------------------------------------------- pooling
def _reseeded(rows: pd.DataFrame, offset: int, tap_gain: float = 0.0) -> pd.DataFrame:
    """seeded_store_rows with training seeds 0, 1 renamed offset, offset + 1 (and TAP solving
    the first 10 * tap_gain trials of each cell too)."""
    rows = rows.copy()
    for s in (1, 0):
        rows["model"] = rows["model"].str.replace(f"@seed{s}", f"@seed{s + offset}")
    tap = rows.model.str.startswith("tap_stage2@")
    rows.loc[tap, "success"] = rows.loc[tap, "success"] | (rows.loc[tap, "trial"] < 10 * tap_gain)
    return rows


def exported_run(comparisons: Path, name: str, rows: pd.DataFrame, episodes: bool = True,
                 **fields) -> Path:
    """comparisons/seeds/<name>/ as `--export-fixtures` writes it, from test rows (without
    `episodes`, as an export made before episodes.csv)."""
    folder = comparisons / RUNS_DIR / name
    folder.mkdir(parents=True)
    seed_summary(rows).to_csv(folder / FILE, index=False)
    paired_tables(rows).to_csv(folder / PAIRED_FILE, index=False)
    if episodes:
        rows[list(EPISODE_COLUMNS)].to_csv(folder / EPISODES_FILE, index=False)
    seeds = sorted({s for s in with_train_seeds(rows)["train_seed"] if s != "-"})
    (folder / RUN_FILE).write_text(json.dumps({
        "scale": "scarce", "real_world_demos": 25, "simpler_demos": 60, "stage1_steps": 5000,
        "stage2_steps": 1500, "train_seeds": seeds, "shared_stage1": True,
        "arms": ["tap_stage2", "standard_bc"], "stage1_trained_steps": [5000]} | fields))
    return folder


def test_pooled_runs_give_the_tables_of_all_their_episodes_together(tmp_path):
    """Two runs with seeds 0, 1 and 2, 3 pool to the tables of all four seeds' episodes: the
    same means, intervals, per-seed values and paired tests. From their episodes.csv every
    metric, SIMPLER Avg-All too; where a part was exported before episodes.csv, from its
    tables alone, every metric but Avg-All."""
    first = seeded_store_rows()
    first.loc[first.task.eq("put_spoon_on_towel") & ~first.success, "partial"] = False
    second = _reseeded(first, 2, tap_gain=0.5)
    a = exported_run(tmp_path, "a", first)
    b = exported_run(tmp_path, "b", second)
    both = pd.concat([first, second[second.model != "expert"]], ignore_index=True)
    run, summary, paired, episodes = pool_runs([a, b])
    pd.testing.assert_frame_equal(summary, seed_summary(both))
    assert "simpler_avg_all" in set(summary.metric)
    pd.testing.assert_frame_equal(episodes.reset_index(drop=True),
                                  both[list(EPISODE_COLUMNS)])
    (b / EPISODES_FILE).unlink()  # an older export
    run, summary, paired, episodes = pool_runs([a, b])
    expected = seed_summary(both, metrics=POOLED_METRICS)
    pd.testing.assert_frame_equal(summary, expected)
    assert set(summary.metric) == set(POOLED_METRICS) and episodes is None
    row = summary.set_index(["metric", "task", "scenario", "model"]).loc[
        ("real_world", "push_pumpkin_left", "standard", "tap_stage2")]
    assert row.seeds == 4 and json.loads(row.per_seed) == {"0": 20.0, "1": 40.0, "2": 50.0,
                                                           "3": 50.0}
    pd.testing.assert_frame_equal(paired, paired_tables(both))
    assert run["train_seeds"] == [0, 1, 2, 3] and run["pooled_from"] == {"a": [0, 1],
                                                                         "b": [2, 3]}
    assert run["stage1_trained_steps"] == [5000, 5000]
    # the data where recorded; each part's Stage 1 digest kept
    for name, sha in (("a", "a" * 64), ("b", "b" * 64)):
        path = tmp_path / RUNS_DIR / name / RUN_FILE
        path.write_text(json.dumps(json.loads(path.read_text()) | {"stage1_sha256": [sha]}))
    b_run = json.loads((b / RUN_FILE).read_text())
    (b / RUN_FILE).write_text(json.dumps(b_run | {"data_seed": 0, "p_object": 0.8}))
    run = pool_runs([a, b])[0]
    assert (run["data_seed"], run["p_object"], run["scale"]) == (0, 0.8, "scarce")
    assert run["stage1_sha256"] == ["a" * 64, "b" * 64]


def test_adding_a_part_pools_it_into_the_exported_run_and_keeps_each_part(tmp_path):
    rows = seeded_store_rows()
    target = exported_run(tmp_path, "scarce", rows)
    before = {f: (target / f).read_bytes() for f in (FILE, PAIRED_FILE, RUN_FILE)}
    part = exported_run(tmp_path / "new", "rep", _reseeded(rows, 3))
    run = add_part(target, part)
    assert run["train_seeds"] == [0, 1, 3, 4]
    parts = target / PARTS_DIR
    assert sorted(p.name for p in parts.iterdir()) == ["rep", "scarce"]
    assert {f: (parts / "scarce" / f).read_bytes() for f in before} == before
    assert find_runs(tmp_path) == [target]  # the parts are not runs of their own
    text = describe_run(target / RUN_FILE)
    assert "training seeds 0, 1, 3, 4" in text
    assert "pooled from the exported runs scarce (seeds 0, 1), rep (seeds 3, 4)" in text
    assert "SIMPLER Avg-All is not pooled" not in text and "one Stage 1 per pooled part" in text
    assert sorted(p.name for p in (parts / "rep").iterdir()) == sorted(
        [FILE, PAIRED_FILE, EPISODES_FILE, RUN_FILE])
    assert len(pd.read_csv(target / EPISODES_FILE)) == len(rows) + (rows.model != "expert").sum()
    assert len(seeds_figure(read_seeds(target / FILE)).axes) == 3  # tasks, Avg-All
    pooled = (target / FILE).read_bytes()
    assert add_part(target, part)["train_seeds"] == [0, 1, 3, 4]  # again: replaced
    assert (target / FILE).read_bytes() == pooled
    third = exported_run(tmp_path / "more", "third", _reseeded(rows, 7))
    assert add_part(target, third)["pooled_from"] == {"rep": [3, 4], "scarce": [0, 1],
                                                         "third": [7, 8]}
    curve = demo_curve([target, seed_run_folder(tmp_path / "other", "fifty", 50)])
    assert set(curve[curve.demos == 25]["seeds"]) == {6}  # every arm's six seeds
    older = exported_run(tmp_path / "old", "older", _reseeded(rows, 11), episodes=False)
    add_part(target, older)  # a part exported before episodes.csv: no Avg-All, no file
    assert not (target / EPISODES_FILE).exists()
    assert "SIMPLER Avg-All is not pooled" in describe_run(target / RUN_FILE)
    assert "simpler_avg_all" not in set(read_seeds(target / FILE).metric)


@pytest.mark.parametrize("part_fields, rename, message", [
    ({"stage2_steps": 3000}, 3, "differ in stage2_steps"),
    ({}, 1, "both hold training seed 1"),
    ({"grounding": True}, 3, "does not pool"),
    ({"data_seed": 1}, 3, "differ in data_seed"),
])
def test_runs_that_do_not_pool_are_refused_and_nothing_moves(tmp_path, part_fields, rename,
                                                             message):
    rows = seeded_store_rows()
    target = exported_run(tmp_path, "scarce", rows, data_seed=0)
    part = exported_run(tmp_path / "new", "rep", _reseeded(rows, rename), **part_fields)
    with pytest.raises(AnalysisError, match=message):
        add_part(target, part)
    assert sorted(p.name for p in target.iterdir()) == sorted([FILE, PAIRED_FILE,
                                                               EPISODES_FILE, RUN_FILE])


@pytest.mark.parametrize("change, message", [
    (lambda e: e.assign(success=e.success.where(e.index != 3, ~e.success)), "successes differ"),
    (lambda e: pd.concat([e, e.iloc[[0]].assign(scenario="lighting_x")]), "cells, trials"),
    (lambda e: e.iloc[1:], "cells, trials"),
    (lambda e: e.assign(model=e.model.where(e.index != 0, "other@seed")), "must be <arm>"),
    (lambda e: e.assign(partial=e.partial.astype(int).astype(str).where(e.index != 0, "yes")),
     "True or False"),
    (lambda e: e.assign(partial=e.partial & ~(e.task.eq("put_spoon_on_towel") & e.model.str.startswith(
        "tap_stage2@") & ~e.success)), "partial successes differ"),
])
def test_an_episodes_file_that_is_not_the_runs_own_is_refused(tmp_path, change, message):
    rows = seeded_store_rows()
    a = exported_run(tmp_path, "a", rows)
    b = exported_run(tmp_path, "b", _reseeded(rows, 2))
    episodes = pd.read_csv(b / EPISODES_FILE)
    change(episodes).to_csv(b / EPISODES_FILE, index=False)
    with pytest.raises(AnalysisError, match=message):
        pool_runs([a, b])


def test_a_percentage_that_is_no_count_of_its_trials_is_refused_when_pooling(tmp_path):
    rows = seeded_store_rows()
    a = exported_run(tmp_path, "a", rows, episodes=False)
    b = exported_run(tmp_path, "b", _reseeded(rows, 2), episodes=False)
    table = b / FILE
    table.write_text(table.read_text().replace('""2"": 20.0', '""2"": 25.0', 1))
    with pytest.raises(AnalysisError, match="25.0% of 10 trials .* is not a count"):
        pool_runs([a, b])
    rows_text = table.read_text()
    table.write_text(rows_text.replace('""2"": 25.0', '""2"": 20.0', 1).replace(
        "}\",20\n", "}\",2000000\n", 1))
    with pytest.raises(AnalysisError, match="not as many per seed"):
        pool_runs([a, b])
    table.write_text(rows_text.replace('""2"": 25.0', '""x"": 20.0', 1))
    with pytest.raises(AnalysisError, match="names seed 'x', not a number"):
        pool_runs([a, b])
    paired = a / PAIRED_FILE
    text = paired.read_text()
    for bad in (",20,0,-8,", ",20,0,8,"):
        paired.write_text(text.replace(",20,0,8,", bad, 1).replace(
            "put_carrot_on_plate,0,", "put_carrot_on_plate,zero,", bad == ",20,0,8,"))
        with pytest.raises(AnalysisError, match="must be counts"):
            read_paired(paired)
    run = json.loads((a / RUN_FILE).read_text())
    for bad in ({"pooled_from": {"../x": [0]}}, {"stage1_sha256": ["not hex"]},
                {"data_seed": "0"}, {"p_object": 2}):
        (a / RUN_FILE).write_text(json.dumps(run | bad))
        with pytest.raises(AnalysisError, match="pooled_from|stage1_sha256|data_seed"):
            read_run(a / RUN_FILE)
