"""An interrupted experiment resumes, then its comparisons and the fixture export, at smoke
scale (a file of its own: the longest test, the suite's one smoke experiment)."""

import json

import pandas as pd
import pytest

from tap_core import checkpoint, experiment
from tap_core.cli import main
from tap_core.errors import ConfigError
from tap_core.evaluation.protocol import EXPERT
from tap_core.evaluation.tables import read_curve
from tap_core.experiment import Experiment, pipeline
from tap_core.scaling.data_efficiency import read_data_efficiency
from tap_core.sim import SHARED_SCENE
from tap_core.store import LabelStore
from tests.test_experiment import RATES, check_smoke_run


@pytest.mark.slow
def test_an_interrupted_experiment_resumes_where_it_stopped(tmp_path, monkeypatch, capsys):
    """Killed during the policies phase, a second run (`tap experiment --grounding`, exporting
    fixtures) keeps the data and Stage 1 (not rebuilt) and continues to what an uninterrupted run leaves
    (check_smoke_run); the phase seconds add up across both runs."""
    out = tmp_path / "exp"
    exp = Experiment(scale="smoke", out=str(out), workers=1, grounding=True)

    def killed(_exp):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "train_policies", killed)
    with pytest.raises(KeyboardInterrupt):
        experiment.run_experiment(exp)
    stage1 = out / "runs" / "stage1" / "final.safetensors"
    mtime, first = stage1.stat().st_mtime_ns, json.loads((out / "phases.json").read_text())
    assert first["stage1"]["done"] and first["policies"]["done"] is False
    monkeypatch.undo()
    plan = {r.phase: r for r in experiment.plan(exp, RATES)}
    assert plan["stage1"].minutes == 0 and plan["stage1"].state == "done"
    assert plan["policies"].minutes > 0 and plan["play"].state == "3/3 episodes"
    capsys.readouterr()
    assert main(["experiment", "--scale", "smoke", "--out", str(out), "--workers", "1",
                 "--grounding", "--export-fixtures", str(tmp_path / "fx_run")]) == 0
    printed = capsys.readouterr().out
    check_smoke_run(out, tmp_path / "fx_run", printed)
    # --grounding: the shared table's demos collected, every policy tested
    # there and scored from its traces (the expert goes down at the object it is told)
    demos = [p.name for p in (out / "data" / "expert" / "episodes").iterdir()]
    assert {d.split("-")[0] for d in demos} >= set(SHARED_SCENE)
    grounding = pd.read_csv(out / "grounding.csv").set_index(["model", "task"])
    assert set(grounding.index.get_level_values("model")) == {"tap_stage2", "standard_bc",
                                                              EXPERT}
    assert grounding.loc[(EXPERT, "all"), "lowest_pct"] == 100.0
    assert "Grounding: the shared table" in printed
    assert stage1.stat().st_mtime_ns == mtime
    again = json.loads((out / "phases.json").read_text())
    assert again["play"]["seconds"] >= first["play"]["seconds"]
    assert again["policies"]["seconds"] >= first["policies"]["seconds"]
    assert all(p["done"] for p in again.values())
    # the data-efficiency comparison: 2 of the 3 demos per real-world task, same rule for both
    table = experiment.data_efficiency(exp, demos=(2,))
    assert set(table["demos"]) == {2, 3} and set(table["model"]) == {"tap_stage2", "standard_bc"}
    subset = experiment.demo_subset(exp, 2)
    tasks = [p.name.split("-")[0] for p in (subset / "episodes").iterdir()]
    assert tasks.count("put_carrot_on_plate") == tasks.count("push_pumpkin_left") == 2
    full = checkpoint.read_sidecar(out / "runs" / "stage2" / "selected.safetensors")
    for run in ("stage2_demos2", "bc_demos2"):
        meta = checkpoint.read_sidecar(out / "runs" / run / "selected.safetensors")
        assert meta["selected_on"] == "val"
        assert meta["provenance"]["data"]["episodes"] < full["provenance"]["data"]["episodes"]
    # the azimuth curve of the selected policies, on test seeds
    curve = experiment.azimuth_curve(exp, sweep="camera.azimuth=-10:10:20", trials=1)
    assert len(curve) == 2 * 2 * 2 and set(curve["strength"]) == {-10.0, 10.0}
    rows = LabelStore(f"sqlite:///{out / 'results-azimuth.db'}", read_only=True).results()
    assert set(rows["split"]) == {"test"} and set(rows["model"]) == {"tap_stage2", "standard_bc"}
    # the Stage 1 scale comparison: nested shares of the task-agnostic episodes
    small, large = (set(p.name for p in (experiment.stage1_subset(exp, share) / "episodes")
                        .iterdir()) for share in (0.4, 0.7))
    assert small < large and {name.startswith("play-") for name in small} == {True, False}
    scale = experiment.stage1_scale(exp, shares=(0.4,))
    assert list(scale["stage1_share"]) == [0.0, 0.4, 1.0]  # BC, the share, the default
    assert list(scale["stage1_episodes"]) == [0, len(small), 3 + 13]  # 3 play, 13 other tasks
    meta = checkpoint.read_sidecar(out / "runs" / "stage2_s40" / "selected.safetensors")
    assert meta["selected_on"] == "val" and meta["provenance"]["train_config"][
        "init_from"].endswith("stage1_s40/final.safetensors")
    s1 = checkpoint.read_sidecar(out / "runs" / "stage1_s40" / "final.safetensors")
    assert s1["provenance"]["data"]["episodes"] == len(small)
    rows = LabelStore(f"sqlite:///{out / 'results-stage1.db'}", read_only=True).results()
    assert set(rows["split"]) == {"test"} and set(rows["model"]) == {"tap_stage2_s40"}
    with pytest.raises(ConfigError, match="share must be in"):
        experiment.stage1_subset(exp, 0.0)
    experiment.export_fixtures(exp, tmp_path / "fx")
    assert (tmp_path / "fx" / "comparisons" / "stage1_scale.csv").is_file()
    exported = read_data_efficiency(tmp_path / "fx" / "comparisons" / "data_efficiency.csv")
    assert set(exported["demos"]) == {2, 3} and (exported["count"] >= 1).all()
    assert read_curve(tmp_path / "fx" / "comparisons" / "azimuth_curve.csv").equals(
        curve.reset_index(drop=True))
