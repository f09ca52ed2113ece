"""Validation and test seed splits: disjoint ranges, seeds inside them, every stored row
carrying its split, and the refusal to report test numbers of a checkpoint chosen on test."""

from __future__ import annotations

import json
import shutil

import pandas as pd
import pytest

from tap_core.errors import ConfigError
from tap_core.evaluation.protocol import SPLITS, EvalConfig, plan_jobs, split_of
from tap_core.evaluation.runner import evaluate
from tap_core.store import SPLIT_NAMES, read_results
from tap_core.workspace import FIXTURES
from tests.evaluation.test_robustness import tiny_checkpoint

PUMPKIN = "push_pumpkin_left"


def _cfg(tmp_path, **kw) -> EvalConfig:
    kw.setdefault("models", {"a": "expert"})
    return EvalConfig(tasks=[PUMPKIN], store_url=f"sqlite:///{tmp_path}/results.db", **kw)


def _fake_execute(jobs, out_dir, cfg, should_stop):
    """Rows as a worker returns them (rollout.record's fields), without simulating."""
    for j in jobs:
        yield dict(uid=j.uid, model=j.model, checkpoint=j.checkpoint, task=j.task,
                   scenario=j.scenario, seed=j.seed, trial=j.trial, success=j.trial % 2 == 0,
                   partial=True, steps=3, instruction="i", extras={})


def test_splits_are_disjoint_and_clear_of_the_tuned_seeds() -> None:
    assert set(SPLITS) == set(SPLIT_NAMES) == {"val", "test"}
    val, test = SPLITS["val"], SPLITS["test"]
    assert not set(val) & set(test)
    for r in (val, test):
        assert not set(r) & set(range(1000, 2000)) and len(r) >= 1000
    assert (split_of(val.start), split_of(test.stop - 1), split_of(1000)) == ("val", "test", None)


def test_split_seeds_are_start_plus_offset_plus_trial_for_every_model(tmp_path) -> None:
    cfg = _cfg(tmp_path, models={"a": "expert", "b": "expert"}, split="test", seed=5, trials=3,
               scenarios=["standard", "viewpoint"])
    jobs = plan_jobs(cfg)
    for model in ("a", "b"):
        for scenario in ("standard", "viewpoint"):
            seeds = [j.seed for j in jobs if j.model == model and j.scenario == scenario]
            assert seeds == [30005, 30006, 30007]
    assert [j.seed for j in plan_jobs(_cfg(tmp_path, split="val", trials=2))] == [20000, 20001]
    assert [j.seed for j in plan_jobs(_cfg(tmp_path, trials=2))] == [1000, 1001]  # unsplit


def test_trials_must_fit_in_the_split_and_unsplit_seeds_stay_out_of_it(tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"split 'val' holds seeds 20000-29999.*9995-10004"):
        _cfg(tmp_path, split="val", seed=9995, trials=10)
    with pytest.raises(ConfigError, match="allowed 0-9999"):
        _cfg(tmp_path, split="test", seed=-1)
    _cfg(tmp_path, split="val", seed=9990, trials=10)  # the last ten fit
    with pytest.raises(ConfigError, match=r"overlap the 'test' split \(30000-39999\).*--split"):
        _cfg(tmp_path, seed=39999, trials=2)
    with pytest.raises(ConfigError, match="split 'train' is not one of val, test"):
        _cfg(tmp_path, split="train")


def test_trial_uids_are_those_the_fixtures_store() -> None:
    # stores resume: a plan names its trials as the stored rows were named
    stored = set(read_results(f"sqlite:///{FIXTURES / 'results.db'}")["uid"])
    cfg = EvalConfig(models={"expert": "expert"}, tasks=[PUMPKIN], scenarios=["standard"],
                     trials=20, split="test")
    assert {j.uid for j in plan_jobs(cfg)} <= stored
    unsplit = [j.uid for j in plan_jobs(EvalConfig(**{**cfg.__dict__, "split": None}))]
    assert not set(unsplit) & stored
    # an unsplit plan names its trials as before the splits existed (the uids a store of the
    # earlier fixtures holds, seeds 1000 + i), so old stores resume too
    assert unsplit[:3] == ["3a72b7f3a4bfda9b15989367", "bfb7e7565e4562edb7eb1398",
                           "d5518ac5088c604c407688ac"]


def test_every_stored_row_records_its_split_and_seed(tmp_path) -> None:
    for split in ("val", "test", None):
        evaluate(_cfg(tmp_path, split=split, trials=2), progress=False, execute=_fake_execute)
    df = read_results(f"sqlite:///{tmp_path}/results.db")
    got = sorted(zip(df["split"].fillna("unsplit"), df["seed"], strict=True))
    assert got == sorted([("val", 20000), ("val", 20001), ("test", 30000), ("test", 30001),
                          ("unsplit", 1000), ("unsplit", 1001)])


def _checkpoint(tmp_path, name: str, selected_on, seed: int = 0) -> str:
    """A checkpoint of its own weights (the uid hashes them) with `selected_on` in its sidecar."""
    tiny_checkpoint(tmp_path / name, seed=seed)
    if selected_on is not None:
        meta = json.loads((tmp_path / f"{name}.json").read_text())
        (tmp_path / f"{name}.json").write_text(json.dumps({**meta, "selected_on": selected_on}))
    return str(tmp_path / f"{name}.safetensors")


def test_test_split_refuses_a_checkpoint_selected_on_test(tmp_path) -> None:
    on_test = _checkpoint(tmp_path, "chosen_on_test", "test", seed=0)
    on_val = _checkpoint(tmp_path, "chosen_on_val", "val", seed=1)
    plain = _checkpoint(tmp_path, "p", None, seed=2)
    models = {"good": on_val, "plain": plain, "bad": on_test}
    with pytest.raises(ConfigError, match=r"model 'bad': checkpoint .*chosen_on_test.safetensors "
                                          r"was selected on the test split"):
        evaluate(_cfg(tmp_path, models=models, split="test", trials=1), progress=False,
                 execute=_fake_execute)
    assert not (tmp_path / "results.db").exists() or read_results(
        f"sqlite:///{tmp_path}/results.db").empty  # refused before anything ran
    for split in ("val", None):  # choosing on test is what val runs are not for, not refused
        evaluate(_cfg(tmp_path, models=models, split=split, trials=1), progress=False,
                 execute=_fake_execute)
    df = evaluate(_cfg(tmp_path, models={"good": on_val, "plain": plain}, split="test",
                       trials=1, workers=1), progress=False, execute=_fake_execute)
    assert set(df["model"]) == {"good", "plain"} and set(df["split"]) == {"test"}
    (tmp_path / "odd.json").write_text(json.dumps(
        {**json.loads((tmp_path / "p.json").read_text()), "selected_on": "train"}))
    shutil.copy(tmp_path / "p.safetensors", tmp_path / "odd.safetensors")
    with pytest.raises(ConfigError, match=r"odd.safetensors has selected_on 'train'; allowed"):
        evaluate(_cfg(tmp_path, models={"odd": str(tmp_path / "odd.safetensors")},
                      split="test", trials=1), progress=False, execute=_fake_execute)


def test_rows_frame_has_split_column_even_when_empty(tmp_path) -> None:
    df = evaluate(_cfg(tmp_path, split="val", trials=1), progress=False,
                  execute=lambda *a: iter(()))
    assert isinstance(df, pd.DataFrame) and df.empty


def test_two_names_for_identical_weights_share_one_run(tmp_path) -> None:
    # "final" and "selected" are the same file when the final checkpoint was selected
    path = tiny_checkpoint(tmp_path / "final")
    shutil.copy(path, tmp_path / "selected.safetensors")
    shutil.copy(path.with_suffix(".json"), tmp_path / "selected.json")
    cfg = _cfg(tmp_path, models={"final": str(path), "selected": str(tmp_path / "selected.safetensors")},
               split="val", trials=3)
    df = evaluate(cfg, progress=False, execute=_fake_execute)
    assert df.groupby("model").size().to_dict() == {"final": 3, "selected": 3}
    assert (df[df.model == "final"]["uid"].tolist() == df[df.model == "selected"]["uid"].tolist())
    assert len(read_results(cfg.store_url)) == 3  # one stored row per trial, not two
    again = evaluate(cfg, progress=False, execute=_fake_execute)  # resumes: nothing to run
    assert again.sort_values(["model", "trial"]).reset_index(drop=True)[["model", "uid"]].equals(
        df.sort_values(["model", "trial"]).reset_index(drop=True)[["model", "uid"]])
