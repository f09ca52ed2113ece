"""AppTest of pages/scaling.py: the paper's sweep, "no own sweep yet", an own sweep beside the
paper's with its intervals, uploads good and bad, and the metric selector."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
from streamlit.testing.v1 import AppTest

from tap_core.scaling import budget_sweep as sweep
from tap_core.workspace import mark_seeded

ROOT = Path(__file__).resolve().parents[2]
PAGE = str(ROOT / "pages" / "scaling.py")
PAPER_SWEEP = ROOT / "fixtures" / "paper" / "tap_appendix_scaling_sweep.csv"


def run_page(workspace: Path, monkeypatch) -> AppTest:
    """The page on `workspace`, which starts empty (not seeded from fixtures/)."""
    workspace.mkdir(parents=True, exist_ok=True)
    mark_seeded(workspace)
    monkeypatch.setenv("TAP_WORKSPACE", str(workspace))
    return AppTest.from_file(PAGE, default_timeout=90).run()


def markdown(at: AppTest) -> str:
    return "\n".join(m.value for m in at.markdown)


def write_own_sweep(workspace: Path) -> Path:
    """A small own sweep (Stage 1 0/1k x Stage 2 0.5k/1k, 10 trials of one task), written with
    the same code `tap sweep` uses; the episode outcomes are made up for the test."""
    rows, cells = [], {}
    for s1 in (0, 1000):
        for s2 in (500, 1000):
            ckpt = f"/runs/{s1}/{s2}.safetensors"
            cells[ckpt] = (s1, s2)
            k = s1 // 250 + s2 // 500  # 1..6 partial successes of 10
            rows += [
                {
                    "checkpoint": ckpt,
                    "task": "put_carrot_on_plate",
                    "partial": t < k,
                    "success": t < k // 2,
                }
                for t in range(10)
            ]
    table = sweep.build_grid(pd.DataFrame(rows), cells, ["put_carrot_on_plate"])
    return sweep.write_grid(table, workspace / "sweeps" / "own-small.csv", {"test": True})


def test_paper_sweep_and_no_own_sweep(tmp_path, monkeypatch):
    at = run_page(tmp_path / "ws", monkeypatch)
    assert not at.exception and not at.error
    assert any("No own sweep yet" in i.value for i in at.info)
    assert at.selectbox(key="metric").value == "avg_all"
    text = markdown(at)
    assert "33.32% at Stage 1 100k, Stage 2 100k (of 90 cells)" in text
    assert "Against Standard BC (paper main table)** (23.15%)" in text
    assert len(at.image) == 2  # heatmap and convergence plot
    labels = [b.proto.label for b in at.get("download_button")]
    assert labels == ["PNG", "PDF", "SVG"] * 2


def test_picking_a_metric_redraws_the_page_on_that_metric(tmp_path, monkeypatch):
    at = run_page(tmp_path / "ws", monkeypatch)
    at.selectbox(key="metric").set_value("carrot_entire").run()
    assert not at.exception and not at.error
    assert "**Mean gradient** of Carrot Entire" in markdown(at)


def test_own_sweep_shown_beside_the_paper(tmp_path, monkeypatch):
    write_own_sweep(tmp_path / "ws")
    at = run_page(tmp_path / "ws", monkeypatch)
    assert not at.exception and not at.error
    assert not any("No own sweep yet" in i.value for i in at.info)
    titles = [s.value for s in at.subheader]
    assert titles == ["Paper (appendix sweep, SIMPLER WidowX)", "Own sweep (own-small.csv)"]
    assert len(at.image) == 4
    intervals = at.dataframe[0].value
    assert {"avg_all_lo", "avg_all_hi", "trials_per_task", "episodes"} <= set(intervals.columns)
    assert "its Standard BC row at Stage 2 1k" in markdown(at)
    # the paper's only metric columns the own sweep lacks say so instead of failing
    at.selectbox(key="metric").set_value("spoon_partial").run()
    assert not at.exception and not at.error
    assert any("no column 'spoon_partial'" in i.value for i in at.info)


def test_upload_of_a_good_sweep(tmp_path, monkeypatch):
    at = run_page(tmp_path / "ws", monkeypatch)
    shifted = pd.read_csv(PAPER_SWEEP)
    shifted["avg_all"] = shifted["avg_all"] / 2
    at.file_uploader[0].upload("half.csv", shifted.to_csv(index=False).encode(), "text/csv").run()
    assert not at.exception and not at.error
    assert [s.value for s in at.subheader][-1] == "Uploaded (half.csv)"
    assert "16.66% at Stage 1 100k, Stage 2 100k" in markdown(at)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda df: df.drop(columns=["avg_entire"]), "column 'avg_entire' is missing"),
        (
            lambda df: df.astype(str).assign(
                avg_all=lambda d: d.avg_all.where(d.index != 89, "n/a")
            ),
            "data row 90 (line 91), column 'avg_all' holds 'n/a'",
        ),
        (lambda df: pd.concat([df, df.iloc[[4]]]), "duplicate cell (stage1 20k, stage2 50k)"),
    ],
    ids=["missing-column", "non-numeric", "duplicate-cell"],
)
def test_bad_upload_shows_the_error(tmp_path, monkeypatch, change, message):
    at = run_page(tmp_path / "ws", monkeypatch)
    data = change(pd.read_csv(PAPER_SWEEP)).to_csv(index=False).encode()
    at.file_uploader[0].upload("bad.csv", data, "text/csv").run()
    assert not at.exception
    errors = [e.value for e in at.error]
    assert len(errors) == 1 and message in errors[0] and "bad.csv" in errors[0]
    assert len(at.subheader) == 1  # the paper's panel is still there, nothing else


def check_comparison_section(tmp_path, monkeypatch, writers, absent: str, said: str,
                             file: str, bad: str) -> AppTest:
    """One comparison section: the note on an empty workspace; with `writers` run into
    comparisons/, no error and `said` in the sentences; with `file` overwritten by `bad`, the
    named error. Returns the page as it was with the good files."""
    at = run_page(tmp_path / "empty", monkeypatch)
    assert any(absent in i.value for i in at.info)
    ws = tmp_path / "ws"
    (ws / "comparisons").mkdir(parents=True)
    for write in writers:
        write(ws / "comparisons")
    good = run_page(ws, monkeypatch)
    assert not good.exception and not good.error
    assert said in markdown(good)
    (ws / "comparisons" / file).write_text(bad)
    at = run_page(ws, monkeypatch)
    assert any("missing column(s)" in e.value for e in at.error)
    return good


def test_data_efficiency_section(tmp_path, monkeypatch):
    from tests.scaling.test_data_efficiency import comparison

    check_comparison_section(
        tmp_path, monkeypatch, [comparison], "No data-efficiency comparison",
        "push_pumpkin_left, standard: TAP above BC at 1 of 2 demo counts",
        "data_efficiency.csv", "demos,model\n1,x\n")


def test_stage1_scale_section(tmp_path, monkeypatch):
    from tests.scaling.test_stage1_scale import comparison

    check_comparison_section(
        tmp_path, monkeypatch, [comparison], "No Stage 1 scale comparison",
        "Avg-Entire: 700 episodes: 9.4, 1200 episodes: 15.6, 1760 episodes: 21.9; rises",
        "stage1_scale.csv", "model,stage1_share\nx,0.5\n")


def test_training_seed_section(tmp_path, monkeypatch):
    from tests.scaling.test_data_efficiency import comparison as data_efficiency
    from tests.scaling.test_seeds import comparison

    good = check_comparison_section(
        tmp_path, monkeypatch, [comparison, data_efficiency],
        "No comparison over training seeds",
        "do not overlap: Standard BC is ahead across seeds and trials",
        "seeds.csv", "metric,task\nx,y\n")
    assert "1 seed" in " ".join(c.value for c in good.caption)  # single-run sections say so


def test_the_training_seed_section_says_what_run_its_table_comes_from(tmp_path, monkeypatch):
    import json

    from tests.scaling.test_seeds import comparison

    ws = tmp_path / "ws"
    (ws / "comparisons").mkdir(parents=True)
    comparison(ws / "comparisons")
    run = {"scale": "scarce", "real_world_demos": 25, "simpler_demos": 60, "stage1_steps": 5000,
           "stage2_steps": 1500, "train_seeds": [0, 1, 2], "shared_stage1": True,
           "arms": ["tap_stage2", "standard_bc", "tap_phi_only", "<b>x</b>"]}
    (ws / "comparisons" / "seeds.json").write_text(json.dumps(run))
    at = run_page(ws, monkeypatch)
    captions = " ".join(c.value for c in at.caption)
    assert "Measured on 25 demos per real-world task" in captions
    assert "1,500 Stage 2 / BC steps" in captions and "one Stage 1 shared" in captions
    assert "TAP, Stage 1's φ only" in captions and "<b>" not in captions  # unknown arm dropped
    (ws / "comparisons" / "seeds.json").write_text(json.dumps(run | {"stage2_steps": "many"}))
    at = run_page(ws, monkeypatch)
    assert not at.exception and any("seeds.json: needs" in w.value for w in at.warning)


def test_two_seed_runs_draw_the_curve_over_demos_and_either_run_can_be_picked(tmp_path,
                                                                            monkeypatch):
    from tests.scaling.test_seeds import seed_run_folder

    ws = tmp_path / "ws"
    seed_run_folder(ws / "comparisons", "scarce", 25)
    seed_run_folder(ws / "comparisons", "scarce50", 50, 1.0)
    at = run_page(ws, monkeypatch)
    assert not at.exception and not at.error
    text = markdown(at)
    assert "push_pumpkin_left, 50 demos (2+ seeds)" in text and "TAP (Stage 2) is ahead" in text
    picker = at.selectbox(key="seed_run")
    assert [str(o) for o in picker.options] == ["25 demos (scarce)", "50 demos (scarce50)"]
    assert "Measured on 25 demos" in " ".join(c.value for c in at.caption)
    at = picker.select_index(1).run()
    assert not at.exception and "Measured on 50 demos" in " ".join(c.value for c in at.caption)
    (ws / "comparisons" / "seeds" / "scarce50" / "seeds.json").write_text('{"x": 1}')
    at = run_page(ws, monkeypatch)
    assert not at.exception and any("scarce50/seeds.json: needs" in w.value for w in at.warning)


def test_a_seed_run_with_a_grounding_table_shows_it_and_a_bad_one_is_one_named_error(
        tmp_path, monkeypatch):
    from tests.scaling.test_seeds import grounding_csv, seed_run_folder

    ws = tmp_path / "ws"
    folder = seed_run_folder(ws / "comparisons", "shared", 25, grounding=True)
    at = run_page(ws, monkeypatch)
    assert not at.exception
    assert "Grounding" not in " ".join(h.value for h in at.subheader)  # none in this run
    path = grounding_csv(folder)
    at = run_page(ws, monkeypatch)
    assert not at.exception and not at.error
    assert any(h.value.startswith("Grounding: the shared table") for h in at.subheader)
    assert "Lowest point on the named object: TAP (Stage 2)" in markdown(at)
    assert "and per shared-table task" in " ".join(c.value for c in at.caption)
    path.write_text("model,task\nx,y\n")
    at = run_page(ws, monkeypatch)
    assert not at.exception and len(at.error) == 1 and "grounding.csv" in at.error[0].value


def test_a_pooled_seed_run_shows_its_seeds_together_and_each_parts_own_table(tmp_path,
                                                                             monkeypatch):
    from tap_core.scaling import pooling, seed_files
    from tests.evaluation.test_stats import seeded_store_rows
    from tests.scaling.test_seeds import _reseeded, exported_run

    ws = tmp_path / "ws"
    target = exported_run(ws / "comparisons", "scarce", seeded_store_rows())
    pooling.add_part(target, exported_run(tmp_path / "new", "rep", _reseeded(seeded_store_rows(), 3)))
    at = run_page(ws, monkeypatch)
    assert not at.exception and not at.error
    captions = " ".join(c.value for c in at.caption)
    assert "training seeds 0, 1, 3, 4" in captions and "pooled from the exported runs" in captions
    assert [e.label for e in at.expander if e.label.startswith("Pooled part")] == [
        "Pooled part rep: its own table", "Pooled part scarce: its own table"]
    (target / pooling.PARTS_DIR / "rep" / seed_files.FILE).write_text("metric\nx\n")
    at = run_page(ws, monkeypatch)
    assert not at.exception and len(at.error) == 1 and "rep" in at.error[0].value
