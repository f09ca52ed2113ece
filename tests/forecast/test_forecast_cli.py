"""`tap forecast train | evaluate | report` end to end on nine fixture episodes (their features
from the session's cache)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
from conftest import STORE, SUBSET

from tap_core.cli import main
from tap_core.forecast.trained import load_detector_file


def test_forecast_cli_on_a_tiny_subset(feature_cache, tmp_path, capsys):
    cache, _ = feature_cache
    ids = [str(i) for i in SUBSET]
    common = ["--store", STORE, "--cache", str(cache.root), "--episodes", *ids]
    out = tmp_path / "forecast"
    assert main(["forecast", "evaluate", *common, "--out", str(out), "--boot", "20",
                 "--detectors", "mlp", "mahalanobis", "elapsed_time",
                 "--curve-splits", "within_task", "--curve-detectors", "mahalanobis"]) == 0
    table = pd.read_csv(out / "episodes.csv.gz")
    assert set(table.split) == {"unseen_task", "within_task"}
    assert set(table.episode_id) <= set(SUBSET) and table.seed.eq(0).all()
    with np.load(out / "curves.npz") as curves:
        assert curves.files and all(k.startswith("within_task/mahalanobis/") for k in curves.files)
    run = json.loads((out / "run.json").read_text())
    assert run["episodes"] == len(SUBSET) and run["seed"] == 0
    assert run["command"].startswith("tap forecast evaluate --store ")
    # pumpkin held out leaves carrot's successes and failures; carrot held out leaves
    # pumpkin's successes alone, so the probe cannot train there and says so
    assert any("mlp" in n and "put_carrot_on_plate" in n for n in run["folds_left_out"])
    capsys.readouterr()
    assert main(["forecast", "report", "--table", str(out / "episodes.csv.gz"), "--boot", "20",
                 "--split", "within_task"]) == 0
    printed = capsys.readouterr().out
    assert "| mahalanobis | tap_stage2 | all |" in printed and "ROC-AUC" in printed
    assert main(["forecast", "train", *common, "--out", str(tmp_path / "det")]) == 0
    trained = load_detector_file(tmp_path / "det" / "tap_stage2-mlp.npz")
    assert trained.meta["arm"] == "tap_stage2" and trained.meta["n_cal"] == 3


def test_report_without_a_table_is_an_error(tmp_path, capsys):
    assert main(["forecast", "report", "--table", str(tmp_path / "none.csv")]) == 2
    assert "tap forecast evaluate" in capsys.readouterr().err
