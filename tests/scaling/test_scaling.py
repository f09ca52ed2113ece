"""Scaling analysis: loading and validating sweeps, the grid, the computed summary, the figures,
and `tap sweep`'s grid building (with the trainer and evaluator replaced by test doubles)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from statsmodels.stats.proportion import proportion_confint

from tap_core import checkpoint
from tap_core.cli import sweep as sweep_cli
from tap_core.data.episode import write_episode
from tap_core.errors import AnalysisError, ConfigError
from tap_core.plotting import figure_bytes
from tap_core.scaling import budget_sweep as sweep
from tap_core.scaling.figures import convergence_figure, heatmap_figure
from tap_core.scaling.table import (
    PAPER_TASKS,
    ScalingConfig,
    describe,
    has_intervals,
    load_reference,
    metric_columns,
    metric_label,
    pivot,
    read_sweep,
    summarize,
    validate_sweep,
)
from tap_core.store import LabelStore
from tests.conftest import SMALL_MODEL, square_episode

PAPER = Path(__file__).resolve().parents[2] / "fixtures" / "paper"
PAPER_SWEEP = PAPER / "tap_appendix_scaling_sweep.csv"
PAPER_MAIN = PAPER / "tap_simpler_main_results.csv"


@pytest.fixture(scope="module")
def paper() -> pd.DataFrame:
    return read_sweep(PAPER_SWEEP)


def paper_text() -> str:
    return PAPER_SWEEP.read_text()


# ---------------------------------------------------------------- the paper's sweep


def test_paper_grid_equals_the_csv(paper):
    raw = pd.read_csv(PAPER_SWEEP)
    assert len(paper) == len(raw) == 90
    grid = pivot(paper, "avg_all")
    assert grid.loc[100, 100] == pytest.approx(33.32)
    assert list(grid.index) == [20, 30, 40, 50, 60, 70, 80, 90, 100]
    assert list(grid.columns) == [10, 20, 30, 40, 50, 60, 70, 80, 90, 100]
    for metric in metric_columns(paper):
        grid = pivot(paper, metric)
        for _, row in raw.iterrows():
            assert grid.loc[row["stage1_steps_k"], row["stage2_steps_k"]] == row[metric]


def test_paper_metric_columns(paper):
    assert metric_columns(paper) == [
        f"{t}_{k}" for t in PAPER_TASKS for k in ("partial", "entire")
    ] + ["avg_partial", "avg_entire", "avg_all"]
    assert metric_label("avg_all") == "Avg-All"
    assert metric_label("carrot_entire") == "Carrot Entire"


def test_heatmap_cells_and_annotations_equal_the_csv(paper):
    fig = heatmap_figure(paper, "avg_all")
    ax = fig.axes[0]
    grid = pivot(paper, "avg_all")
    mesh = np.asarray(ax.collections[0].get_array()).reshape(grid.shape)
    np.testing.assert_array_equal(mesh, grid.to_numpy())
    texts = [t.get_text() for t in ax.texts]
    assert len(texts) == 90
    i, j = list(grid.index).index(100), list(grid.columns).index(100)
    assert texts[i * grid.shape[1] + j] == "33.3"
    assert [t.get_text() for t in ax.get_xticklabels()][-1] == "100k"


HALF_COLUMN_PX = 450  # the page's half-width column in a 1400 px window (measured in Chromium)


def _px(fig, points: float) -> float:
    """How tall `points` of text are once the figure is shown HALF_COLUMN_PX wide."""
    return points * HALF_COLUMN_PX / fig.get_figwidth() / 72


def test_heatmap_numbers_are_legible_in_a_half_width_column(paper):
    """The page shows each sweep's heatmap in a column about 450 px wide: the paper's 10 x 9
    cell numbers must then be at least 11 px tall, and so must an own sweep's numbers with
    their intervals."""
    own = paper[paper["stage1_steps_k"].isin([0, 50, 100])
                & paper["stage2_steps_k"].isin([10, 50, 100])]
    own = own.assign(avg_all_lo=own["avg_all"] - 5, avg_all_hi=own["avg_all"] + 5)
    for df in (paper, own):
        fig = heatmap_figure(df, "avg_all")
        sizes = {_px(fig, t.get_fontsize()) for t in fig.axes[0].texts}
        assert sizes and min(sizes) >= 11, sizes


def test_the_convergence_lines_tell_apart_and_their_legend_is_legible_and_whole(paper):
    """Nine Stage 1 budgets: each line its own colour and marker; the legend's text at least
    11 px tall in a half-width column, and inside the figure (a narrow column cuts nothing)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = convergence_figure(paper, "avg_all", reference=23.15)
    solid = [ln for ln in fig.axes[0].get_lines() if ln.get_linestyle() == "-"]
    assert len({ln.get_marker() for ln in solid}) == len(solid) == 9
    assert len({tuple(ln.get_color()) for ln in solid}) == 9
    (legend,) = fig.legends
    assert min(_px(fig, t.get_fontsize()) for t in legend.get_texts()) >= 11
    renderer = FigureCanvasAgg(fig).get_renderer()
    fig.draw(renderer)
    box, whole = legend.get_window_extent(renderer), fig.bbox
    assert whole.x0 <= box.x0 and box.x1 <= whole.x1 and whole.y0 <= box.y0 and box.y1 <= whole.y1


def test_reference_is_read_from_the_main_table():
    row = load_reference(PAPER_MAIN, "Standard BC")
    assert row["avg_all"] == pytest.approx(23.15)
    with pytest.raises(AnalysisError, match="no model 'Nobody'"):
        load_reference(PAPER_MAIN, "Nobody")


def test_convergence_lines_and_dashed_reference(paper):
    fig = convergence_figure(paper, "avg_all", reference=23.15)
    lines = fig.axes[0].get_lines()
    solid = [ln for ln in lines if ln.get_linestyle() == "-"]
    dashed = [ln for ln in lines if ln.get_linestyle() == "--"]
    assert len(solid) == 9  # one per Stage 1 budget
    assert len(dashed) == 1 and set(dashed[0].get_ydata()) == {23.15}
    last = solid[-1]
    assert list(last.get_xdata()) == list(range(10, 101, 10))
    assert last.get_ydata()[-1] == pytest.approx(33.32)


@pytest.mark.parametrize(
    ("fmt", "magic"), [("png", b"\x89PNG"), ("pdf", b"%PDF"), ("svg", b"<svg")]
)
def test_the_heatmap_exports_in_each_format_with_its_magic_bytes(paper, fmt, magic):
    data = figure_bytes(heatmap_figure(paper), fmt)
    assert magic in data[:400]


def test_figure_export_unknown_format(paper):
    with pytest.raises(AnalysisError, match="'jpg'.*png, pdf, svg"):
        figure_bytes(heatmap_figure(paper), "jpg")


def test_the_paper_sweep_summary_finds_its_best_cell_and_a_flattening_stage2_gain(paper):
    s = summarize(paper, reference=23.15)
    assert (s.best_stage1_k, s.best_stage2_k, s.best_value) == (100, 100, 33.32)
    assert s.cells == 90
    raw = pd.read_csv(PAPER_SWEEP)
    assert s.cells_above_reference == int((raw["avg_all"] > 23.15).sum())
    assert s.stage2_gradient > s.stage2_late_gradient  # the early rise flattens out
    text = "\n".join(describe(s))
    assert "33.32% at Stage 1 100k, Stage 2 100k" in text


# ---------------------------------------------------------------- malformed sweeps


def _corrupt(text: str, old: str, new: str) -> bytes:
    assert old in text
    return text.replace(old, new, 1).encode()


def test_missing_column_is_named():
    df = pd.read_csv(PAPER_SWEEP).drop(columns=["avg_all"])
    with pytest.raises(AnalysisError, match="column 'avg_all' is missing"):
        read_sweep(df.to_csv(index=False).encode(), name="x.csv")


def test_missing_half_of_a_task_pair_is_named():
    df = pd.read_csv(PAPER_SWEEP).drop(columns=["carrot_entire"])
    with pytest.raises(AnalysisError, match="column 'carrot_entire' is missing"):
        read_sweep(df.to_csv(index=False).encode())


def test_missing_key_column_is_named():
    df = pd.read_csv(PAPER_SWEEP).drop(columns=["stage2_steps_k"])
    with pytest.raises(AnalysisError, match="'stage2_steps_k' is missing"):
        read_sweep(df.to_csv(index=False).encode())


def test_non_numeric_cell_names_row_and_column():
    data = _corrupt(paper_text(), "20,30,16.7,4.2,25.0", "20,30,16.7,4.2,abc")
    with pytest.raises(AnalysisError) as err:
        read_sweep(data, name="bad.csv")
    msg = str(err.value)
    assert "bad.csv" in msg and "data row 3 (line 4)" in msg
    assert "'carrot_partial'" in msg and "'abc'" in msg


def test_empty_cell_is_an_error():
    data = _corrupt(paper_text(), "20,10,8.3,", "20,10,,")
    with pytest.raises(AnalysisError, match=r"data row 1 .*'spoon_partial' holds ''"):
        read_sweep(data)


def test_duplicate_cell_names_both_rows():
    data = _corrupt(paper_text(), "\n20,20,", "\n20,10,")
    with pytest.raises(
        AnalysisError, match=r"duplicate cell \(stage1 20k, stage2 10k\).*rows 1, 2"
    ):
        read_sweep(data)


def test_out_of_range_values():
    with pytest.raises(AnalysisError, match="'spoon_partial' is 120; expected a success rate"):
        read_sweep(_corrupt(paper_text(), "20,10,8.3,", "20,10,120,"))
    with pytest.raises(AnalysisError, match="'stage1_steps_k' is -20"):
        read_sweep(_corrupt(paper_text(), "\n20,10,", "\n-20,10,"))


def test_empty_and_header_only_files():
    with pytest.raises(AnalysisError, match="empty"):
        read_sweep(b"")
    with pytest.raises(AnalysisError, match="no data rows"):
        read_sweep(paper_text().splitlines()[0].encode())


# ---------------------------------------------------------------- the summary on a constructed grid


def _grid_frame(fn, s1s, s2s) -> pd.DataFrame:
    rows = []
    for a in s1s:
        for b in s2s:
            v = float(fn(a, b))
            rows.append(
                {
                    "stage1_steps_k": a,
                    "stage2_steps_k": b,
                    "t_partial": v,
                    "t_entire": v,
                    "avg_partial": v,
                    "avg_entire": v,
                    "avg_all": v,
                }
            )
    return validate_sweep(pd.DataFrame(rows).astype(str))


def test_gradients_of_a_plane_are_its_slopes():
    # uneven Stage 1 spacing: np.gradient on the real budgets must still give the slope
    df = _grid_frame(lambda a, b: 5 + 0.4 * a + 0.1 * b, [0, 10, 30, 60], [10, 20, 40])
    s = summarize(df)
    assert s.stage1_gradient == pytest.approx(0.4)
    assert s.stage2_gradient == pytest.approx(0.1)
    assert (s.best_stage1_k, s.best_stage2_k) == (60, 40)
    assert s.best_value == pytest.approx(5 + 24 + 4)
    assert s.ceiling_spearman == pytest.approx(1.0)
    assert "the Stage 1 budget moves it more (4.0x)" in describe(s)[0]
    assert "more Stage 1 steps raise it and more Stage 2 steps raise it" in describe(s)[0]


def test_the_sentences_say_which_way_a_budget_moves_success():
    """An effect that lowers success is said to lower it (not only to "matter more"), and the
    Standard BC row's saturation is named as BC's, apart from the median row's."""
    df = _grid_frame(lambda a, b: 50 - 0.5 * a + 0.2 * b, [0, 10, 30], [10, 20, 40])
    text = describe(summarize(df))
    assert "the Stage 1 budget moves it more (2.5x)" in text[0]
    assert "more Stage 1 steps lower it and more Stage 2 steps raise it" in text[0]
    assert "the Standard BC row (Stage 1 = 0) by Stage 2 " in text[2]
    flat = describe(summarize(_grid_frame(lambda a, b: 7.0, [0, 10], [10, 20])))
    assert "neither budget changes it; on average more Stage 1 steps do not change it" in flat[0]


def test_early_saturation_is_detected():
    # every row reaches its plateau (= the Stage 1 budget) at Stage 2 = 20 of 10..100
    df = _grid_frame(lambda a, b: a * min(b, 20) / 20, [10, 20, 30], range(10, 101, 10))
    s = summarize(df)
    assert list(s.rows["saturation_stage2_k"]) == [20, 20, 20]
    assert s.median_saturation_k == 20 and s.saturates_early
    assert s.stage2_late_gradient == pytest.approx(0.0)
    assert "by Stage 2 20k, within the early" in describe(s)[2]


def test_late_saturation_is_detected():
    df = _grid_frame(lambda a, b: a * b / 100, [10, 20, 30], range(10, 101, 10))
    s = summarize(df)
    assert list(s.rows["saturation_stage2_k"]) == [90, 90, 90]  # 90% of the best at 90k
    assert not s.saturates_early
    assert "by Stage 2 90k, past the early" in describe(s)[2]


def test_missing_cells_are_skipped():
    df = _grid_frame(lambda a, b: 2 * a + b, [10, 20], [10, 20, 30]).iloc[:-1]
    grid = pivot(df, "avg_all")
    assert math.isnan(grid.loc[20, 30])
    s = summarize(df)
    assert (s.best_stage1_k, s.best_stage2_k, s.cells) == (20, 20, 5)


def test_scaling_config_validation():
    with pytest.raises(AnalysisError, match="saturation_fraction"):
        ScalingConfig(saturation_fraction=0)
    with pytest.raises(AnalysisError, match="early_fraction"):
        ScalingConfig(early_fraction=1.5)
    with pytest.raises(AnalysisError, match="unknown metric 'nope'"):
        summarize(
            _grid_frame(lambda a, b: a, [1, 2], [1, 2]), ScalingConfig("nope")
        )


# ---------------------------------------------------------------- tap sweep (test doubles below)


def test_wilson_matches_statsmodels():
    for k, n in [(0, 24), (5, 24), (24, 24), (7, 20)]:
        lo, hi = proportion_confint(k, n, alpha=0.05, method="wilson")
        assert sweep.wilson(k, n) == pytest.approx((100 * lo, 100 * hi))


class FakeTrainer:
    """Test double for tap_core.train.train: records each run and writes empty step files."""

    def __init__(self, exist_ok: bool = False):
        self.runs: list[dict] = []
        self.exist_ok = exist_ok

    def __call__(self, **kw) -> Path:
        self.runs.append(kw)
        out = Path(kw["out"])
        out.mkdir(parents=True, exist_ok=self.exist_ok)
        for step in range(kw["eval_every"], kw["steps"] + 1, kw["eval_every"]):
            (out / f"step-{step:08d}.safetensors").write_bytes(b"")
        (out / "final.safetensors").write_bytes(b"")
        return out / "final.safetensors"


def fake_evaluate(cells_success):
    """Test double for evaluate(): per checkpoint and task, `trials` episode rows whose first
    k are partial successes and first k // 2 entire successes, k from `cells_success`."""

    def evaluate(checkpoints, tasks, scenarios, trials, workers, split, store_url=None,
                 keep_videos=""):
        evaluate.splits.append(split)
        rows = []
        for ckpt in checkpoints:
            for task in tasks:
                k = cells_success(ckpt, task)
                for trial in range(trials):
                    rows.append(
                        {
                            "checkpoint": ckpt,
                            "task": task,
                            "scenario": scenarios[0],
                            "trial": trial,
                            "partial": trial < k,
                            "success": trial < k // 2,
                        }
                    )
        return pd.DataFrame(rows)

    evaluate.splits = []
    return evaluate


def test_sweep_trains_one_stage1_run_and_evaluates_every_cell(tmp_path):
    cfg = sweep.SweepConfig(
        stage1_steps=[200, 400, 0],
        stage2_steps=[100, 300],
        data_play=[tmp_path / "play"],
        data_expert=[tmp_path / "expert"],
        out=tmp_path / "run",
        trials=10,
        tasks=["put_carrot_on_plate", "push_pumpkin_left"],
        csv=tmp_path / "sweeps" / "mine.csv",
    )
    trainer = FakeTrainer()

    def success(ckpt, task):  # depends on the cell, so rows must map back to their cell
        s1 = 0 if "standard_bc" in ckpt else int(Path(ckpt).parent.name.split("-")[-1])
        s2 = int(Path(ckpt).stem.split("-")[-1]) if "step-" in ckpt else 300
        return min(10, s1 // 100 + s2 // 100 + (task == "push_pumpkin_left"))

    evaluate = fake_evaluate(success)
    table = sweep.run_sweep(cfg, train=trainer, evaluate=evaluate)
    assert evaluate.splits == ["test"]  # a sweep reports on test seeds unless told otherwise
    stages = [(r["stage"], r["steps"], r["eval_every"], r.get("init_from")) for r in trainer.runs]
    assert stages[0] == ("inverse_dynamics", 400, 200, None)
    assert stages[1] == ("behavior_cloning", 300, 100, None)  # Standard BC from scratch
    assert [Path(r["init_from"]).name for r in trainer.runs[2:]] == [
        "step-00000200.safetensors",
        "step-00000400.safetensors",
    ]
    assert len(table) == 6
    back = read_sweep(cfg.csv)  # the written CSV is what the page reads
    cell = back[(back.stage1_steps_k == 0.4) & (back.stage2_steps_k == 0.3)].iloc[0]
    # carrot: k = 4 + 3 = 7 of 10 partial, 3 entire; pumpkin: k = 8, 4 entire
    assert cell["carrot_partial"] == 70 and cell["carrot_entire"] == 30
    assert cell["push_pumpkin_left_partial"] == 80 and cell["push_pumpkin_left_entire"] == 40
    assert cell["avg_partial"] == 75 and cell["avg_all"] == pytest.approx(55)
    assert cell["trials_per_task"] == 10 and cell["episodes"] == 20
    lo, hi = proportion_confint(7, 10, method="wilson")
    assert (cell["carrot_partial_lo"], cell["carrot_partial_hi"]) == pytest.approx(
        (100 * lo, 100 * hi), abs=0.006
    )
    bc = back[back.stage1_steps_k == 0]
    assert list(bc["stage2_steps_k"]) == [0.1, 0.3]
    assert has_intervals(back, "avg_all")
    assert cfg.csv.with_suffix(".json").is_file()

    # a second run finds every checkpoint and trains nothing
    again = FakeTrainer()
    sweep.run_sweep(cfg, train=again, evaluate=fake_evaluate(success))
    assert again.runs == []

    # an interrupted Stage 2 run (a checkpoint missing, resume state left) is resumed
    bc_run = tmp_path / "run" / "standard_bc"
    (bc_run / "step-00000300.safetensors").unlink()
    (bc_run / "final.safetensors").unlink()
    (bc_run / "resume.safetensors").write_bytes(b"")
    resumed = FakeTrainer(exist_ok=True)
    sweep.run_sweep(cfg, train=resumed, evaluate=fake_evaluate(success))
    assert [(Path(r["out"]).name, r.get("resume")) for r in resumed.runs] == [("standard_bc", True)]


def test_build_grid_refuses_unknown_evaluation_rows(tmp_path):
    episodes = pd.DataFrame({"checkpoint": ["a"], "task": ["t"], "ok": [True]})
    with pytest.raises(AnalysisError, match=r"lack column\(s\) \['partial', 'success'\]"):
        sweep.build_grid(episodes, {"a": (0, 100)}, ["t"])
    episodes = pd.DataFrame({"checkpoint": ["a"], "task": ["t"], "partial": [1], "success": [0]})
    with pytest.raises(AnalysisError, match="no episodes for checkpoint b"):
        sweep.build_grid(episodes, {"a": (0, 100), "b": (100, 100)}, ["t"])


def test_sweep_config_validation(tmp_path):
    base = dict(data_play=[tmp_path], data_expert=[tmp_path], out=tmp_path, csv=tmp_path / "x.csv")
    with pytest.raises(ConfigError, match="stage2_steps is empty"):
        sweep.SweepConfig(stage1_steps=[100], stage2_steps=[], **base)
    with pytest.raises(ConfigError, match="trials must be >= 1"):
        sweep.SweepConfig(stage1_steps=[100], stage2_steps=[100], trials=0, **base)
    cfg = sweep.SweepConfig(stage1_steps=[300, 100, 100, 0], stage2_steps=[50], **base)
    assert cfg.stage1_steps == [100, 300]


def test_sweep_cli_parses_budgets(tmp_path):
    def parse(argv):
        return sweep_cli.parse(sweep_cli.SweepArgs, argv, "tap sweep", sweep_cli._step_counts())

    args = parse(
        ["--stage1-steps", "500", "1k", "--stage2-steps", "2k", "--data-play", "p",
         "--data-expert", "e", "--out", str(tmp_path), "--trials", "4"]
    )  # fmt: skip
    assert args.config.stage1_steps == [500, 1000] and args.config.stage2_steps == [2000]
    with pytest.raises(SystemExit):
        parse(["--stage1-steps", "x", "--stage2-steps", "1"])


def test_sweep_with_the_real_trainer(square_data, tmp_path):
    """The sweep's TrainConfig arguments and checkpoint names against tap_core.train itself
    (evaluation is still the test double: every checkpoint gets the same made-up outcomes)."""
    cfg = sweep.SweepConfig(
        stage1_steps=[10, 20],
        stage2_steps=[10],
        data_play=[square_data],
        data_expert=[square_data],
        out=tmp_path / "run",
        trials=4,
        tasks=["square"],
        csv=tmp_path / "grid.csv",
        train_options={"model": SMALL_MODEL, "val_samples": 16, "batch_size": 16},
    )
    table = sweep.run_sweep(cfg, evaluate=fake_evaluate(lambda ckpt, task: 2))
    assert list(zip(table.stage1_steps_k, table.stage2_steps_k, strict=True)) == [
        (0, 0.01),
        (0.01, 0.01),
        (0.02, 0.01),
    ]
    meta = checkpoint.read_sidecar(tmp_path / "run" / "stage2-from-00000020" / "final.json")
    assert meta["stage"] == "behavior_cloning"
    init = meta["provenance"]["train_config"]["init_from"]
    assert Path(init).name == "step-00000020.safetensors"
    assert checkpoint.read_sidecar(init)["stage"] == "inverse_dynamics"
    bc = checkpoint.read_sidecar(tmp_path / "run" / "standard_bc" / "final.json")
    assert bc["provenance"]["train_config"]["init_from"] is None
    assert (table["square_partial"] == 50).all()


def test_sweep_options_and_reserved_fields(tmp_path):
    base = dict(data_play=[tmp_path], data_expert=[tmp_path], out=tmp_path, csv=tmp_path / "x.csv")
    with pytest.raises(ConfigError, match=r"may not set \['steps'\]"):
        sweep.SweepConfig(stage1_steps=[1], stage2_steps=[1], train_options={"steps": 3}, **base)
    assert sweep_cli.parse_option("lr=3e-4") == ("lr", 3e-4)
    assert sweep_cli.parse_option("augment=true") == ("augment", True)
    assert sweep_cli.parse_option("name=abc") == ("name", "abc")
    with pytest.raises(ConfigError, match="not KEY=VALUE"):
        sweep_cli.parse_option("novalue")


def test_sweep_refuses_unknown_tasks_and_scenarios_before_training(tmp_path):
    base = dict(data_play=[tmp_path], data_expert=[tmp_path], out=tmp_path, csv=tmp_path / "x.csv")
    sweep.check_protocol(sweep.SweepConfig(stage1_steps=[1], stage2_steps=[1], **base))
    cfg = sweep.SweepConfig(stage1_steps=[1], stage2_steps=[1], tasks=["fly"], **base)
    with pytest.raises(ConfigError, match=r"unknown task\(s\) \['fly'\].*put_carrot_on_plate"):
        sweep.check_protocol(cfg)
    cfg = sweep.SweepConfig(stage1_steps=[1], stage2_steps=[1], scenario="moon", **base)
    with pytest.raises(ConfigError, match="unknown scenario 'moon'.*viewpoint"):
        sweep.check_protocol(cfg)


@pytest.mark.slow
def test_sweep_end_to_end_with_the_real_evaluator(tmp_path):
    """Real trainer and real evaluation (one sim episode per cell): the grid's rows are the
    store's episodes, one per cell, under the cell's model name."""
    rng = np.random.default_rng(0)
    for i in range(4):
        write_episode(tmp_path / "play", square_episode(rng, size=128, side=20), name=f"p{i}")
        ep = square_episode(
            rng, size=128, side=20, instruction="put the carrot on the plate", source="expert"
        )
        write_episode(tmp_path / "expert", ep, name=f"e{i}")
    cfg = sweep.SweepConfig(
        stage1_steps=[10],
        stage2_steps=[10],
        data_play=[tmp_path / "play"],
        data_expert=[tmp_path / "expert"],
        out=tmp_path / "run",
        trials=1,
        tasks=["put_carrot_on_plate"],
        csv=tmp_path / "grid.csv",
        train_options={"model": {**SMALL_MODEL, "image_size": 128}, "val_samples": 8,
                       "batch_size": 8},
    )
    table = sweep.run_sweep(cfg)
    assert list(zip(table.stage1_steps_k, table.stage2_steps_k, strict=True)) == [
        (0, 0.01),
        (0.01, 0.01),
    ]
    store = LabelStore(f"sqlite:///{tmp_path / 'run' / 'results.db'}")
    rows = store.results()
    store.close()
    assert sorted(rows["model"]) == [
        "stage2-from-00000010-step-00000010",
        "standard_bc-step-00000010",
    ]
    for _, row in rows.iterrows():
        s1 = 0.01 if row["model"].startswith("stage2") else 0.0
        cell = table[table.stage1_steps_k == s1].iloc[0]
        assert cell["carrot_entire"] == 100 * bool(row["success"])
        assert cell["carrot_partial"] == 100 * bool(row["partial"])
    assert (table["episodes"] == 1).all()
    assert len(read_sweep(cfg.csv)) == 2
