"""`tap forecast train | evaluate | report` end to end on nine fixture episodes (their features
from the session's cache)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
from synthetic import SPREAD, STORE, SUBSET

from tap_core.cli import main
from tap_core.forecast.tables import METRIC_FILES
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
    # the subset is all standard scenario: no perturbation to hold out, said so
    assert any(n.startswith("unseen_scenario tap_stage2: left out") and "perturbed" in n
               for n in run["folds_left_out"])
    assert run["splits"] == ["unseen_task", "within_task"]
    capsys.readouterr()
    assert main(["forecast", "report", "--table", str(out / "episodes.csv.gz"), "--boot", "20",
                 "--split", "within_task"]) == 0
    printed = capsys.readouterr().out
    assert "| mahalanobis | tap_stage2 | all |" in printed and "ROC-AUC" in printed
    table = table[(table.split == "within_task") & (table.detector == "mahalanobis")]
    subtypes = sorted(table[~table.success.astype(bool)].subtype.dropna().unique())
    assert subtypes and (out / METRIC_FILES["subtype"]).is_file()
    assert main(["forecast", "report", "--table", str(out / "episodes.csv.gz"), "--boot", "20",
                 "--split", "within_task", "--by", "subtype"]) == 0
    printed = capsys.readouterr().out
    for subtype in subtypes:  # each subtype's failures against every success of the arm
        n_fail = int((table.subtype == subtype).sum())
        n_ok = int(table.success.astype(bool).sum())
        assert f"| mahalanobis | tap_stage2 | {subtype} | {n_fail} / {n_ok} |" in printed
    assert main(["forecast", "train", *common, "--out", str(tmp_path / "det")]) == 0
    trained = load_detector_file(tmp_path / "det" / "tap_stage2-mlp.npz")
    assert trained.meta["arm"] == "tap_stage2" and trained.meta["n_cal"] == 3


def test_report_without_a_table_is_an_error(tmp_path, capsys):
    assert main(["forecast", "report", "--table", str(tmp_path / "none.csv")]) == 2
    assert "tap forecast evaluate" in capsys.readouterr().err


def test_plan_counts_what_is_missing_and_stac_merges_into_a_table(feature_cache, tmp_path,
                                                                   capsys):
    cache, _ = feature_cache
    ids = [str(i) for i in SUBSET]
    common = ["--store", STORE, "--cache", str(cache.root), "--episodes", *ids]
    assert main(["forecast", "evaluate", *common, "--plan", "--detectors", "stac",
                 "--stac-copies", "3"]) == 0
    printed = capsys.readouterr().out
    # the features are cached; a spread of 3 copies is not (the session's has 2)
    assert "- tap_stage2 (native): 9 episodes, 540 steps; features to compute: 0 episodes" \
        in printed
    assert "action spread to compute: 9 episodes (540 steps x 3 copies = 1620 forwards)" \
        in printed and "9 episodes to restore and render" in printed
    assert not (tmp_path / "forecast").exists()
    out = tmp_path / "forecast"
    assert main(["forecast", "evaluate", *common, "--out", str(out), "--boot", "20",
                 "--detectors", "mlp", "elapsed_time", "--splits", "within_task"]) == 0
    first = pd.read_csv(out / "episodes.csv.gz")
    merged = tmp_path / "merged"
    assert main(["forecast", "evaluate", *common, "--out", str(merged), "--boot", "20",
                 "--detectors", "stac", "--splits", "within_task", "--stac-copies",
                 str(SPREAD.k), "--merge-with", str(out / "episodes.csv.gz")]) == 0
    table = pd.read_csv(merged / "episodes.csv.gz")
    assert set(table.detector) == {"mlp", "elapsed_time", "stac"}
    assert len(table[table.detector == "stac"]) == len(SUBSET)
    kept = table[table.detector == "mlp"].reset_index(drop=True)
    pd.testing.assert_frame_equal(kept, first[first.detector == "mlp"].reset_index(drop=True),
                                  check_dtype=False)
    metrics = pd.read_csv(merged / METRIC_FILES["category"])
    assert {"stac", "mlp"} <= set(metrics.detector)
    run = json.loads((merged / "run.json").read_text())
    assert run["detectors"] == ["elapsed_time", "mlp", "stac"]
    assert main(["forecast", "evaluate", *common, "--out", str(tmp_path / "x"), "--detectors",
                 "stac", "--seed", "1", "--merge-with", str(out / "episodes.csv.gz")]) == 2
    assert "seed" in capsys.readouterr().err


def test_report_pools_training_seeds_when_the_table_has_them(tmp_path, capsys):
    rng = np.random.default_rng(0)
    rows = []
    for model in ("tap_stage2", "tap_stage2@seed1", "tap_stage2@seed2"):
        for det in ("mlp", "elapsed_time"):
            for i in range(20):
                fail = i % 2 == 0
                rows.append({"split": "unseen_task", "seed": 0, "detector": det,
                             "model": model, "uid": f"{model}-{i}", "episode_id": i,
                             "task": f"t{i % 3}", "scenario": "standard", "success": not fail,
                             "length": 60, "cutoff": 60,
                             "score": rng.normal(fail, 1) if det == "mlp" else 0.0,
                             "alarm_0.05": np.nan, "alarm_0.1": 3.0 if fail else np.nan,
                             "category": "execution" if fail else "success",
                             "onset": 8.0 if fail else np.nan})
    path = tmp_path / "episodes.csv.gz"
    pd.DataFrame(rows).to_csv(path, index=False)
    assert main(["forecast", "report", "--table", str(path), "--boot", "30"]) == 0
    printed = capsys.readouterr().out
    assert "| mlp | tap_stage2@seed1 | all |" in printed  # each seed's own row
    assert "## Over training seeds (unseen_task" in printed
    assert "| mlp | tap_stage2 | all | 3 | 30 / 30 |" in printed and "vs elapsed_time" in printed
    fixture_like = tmp_path / "one.csv.gz"
    pd.DataFrame(rows[:40]).to_csv(fixture_like, index=False)  # one untagged arm only
    assert main(["forecast", "report", "--table", str(fixture_like), "--boot", "30"]) == 0
    assert "Over training seeds" not in capsys.readouterr().out
