"""The experiment end to end at smoke scale, and the evaluation protocol's tables."""

import json
import os
import re
import shutil
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tap_core import checkpoint, experiment
from tap_core.cli import main
from tap_core.errors import ConfigError
from tap_core.evaluation import runner
from tap_core.evaluation.protocol import EXPERT, EvalConfig, parse_models, plan_jobs
from tap_core.evaluation.tables import real_world_table, seed_summary, simpler_table, wilson
from tap_core.experiment import (
    SCALES,
    Experiment,
    format_plan,
    measure_rates,
    phases,
    plan,
    planning,
)
from tap_core.sim import SHARED_SCENE
from tap_core.store import LabelStore
from tap_core.train import TrainConfig
from tests.conftest import SMALL_MODEL
from tests.evaluation.test_robustness import tiny_checkpoint
from tests.evaluation.test_splits import _fake_execute


def check_smoke_run(out: Path, fx: Path, printed: str) -> None:
    """What `tap experiment --scale smoke --out OUT --export-fixtures FX` leaves, once all its
    phases are done (tests/test_experiment_resume.py runs it, resumed after a kill, so that
    the suite runs the smoke experiment once)."""
    report = json.loads((out / "experiment.json").read_text())
    assert set(report["checkpoints"]) == {"stage1", "stage2", "bc"}
    assert json.loads((out / "recipe.json").read_text())["scale_config"] == report["scale_config"]
    assert checkpoint.load(report["checkpoints"]["stage1"]).stage == "inverse_dynamics"
    s2 = checkpoint.read_sidecar(report["checkpoints"]["stage2"])
    bc = checkpoint.read_sidecar(report["checkpoints"]["bc"])
    # Stage 2 starts from Stage 1; BC from scratch; identical data and steps
    assert s2["provenance"]["train_config"]["init_from"].endswith("stage1/final.safetensors")
    assert bc["provenance"]["train_config"]["init_from"] is None
    assert s2["provenance"]["data"] == bc["provenance"]["data"]
    assert s2["provenance"]["step"] == bc["provenance"]["step"]
    s1 = checkpoint.read_sidecar(report["checkpoints"]["stage1"])
    assert all(meta["provenance"]["train_config"]["augment"] for meta in (s1, s2, bc))
    df = LabelStore(f"sqlite:///{out / 'results.db'}").results()
    models = set(df["model"])
    assert models == {"tap_stage2", "standard_bc", EXPERT}
    # every model met identical initial states
    seeds = df.groupby("model").apply(lambda g: tuple(sorted(zip(g.task, g.scenario, g.seed, strict=True))))
    assert len(set(seeds)) == 1
    assert df[df.model == EXPERT]["success"].all()  # the ceiling
    assert "SIMPLER layout" in printed and "Real-world layout" in printed
    assert (fx / "checkpoints" / "stage2.safetensors").is_file()
    assert (fx / "results.db").is_file()
    # the export holds the stored rows' videos and traces, not val's
    exported = LabelStore(f"sqlite:///{fx / 'results.db'}", read_only=True).results()
    stored = {f for col in ("video", "trace") for f in exported[col].dropna()}
    copied = {str(p.relative_to(fx)) for p in (fx / "eval").rglob("*")
              if p.suffix in (".mp4", ".npz")}
    assert copied == stored and not any("@" in f for f in copied)
    assert report["timings_s"]["total"] == pytest.approx(
        sum(p["seconds"] for p in json.loads((out / "phases.json").read_text()).values()), abs=1)
    # the policies were chosen on val, and the reported rows are test rows of those only
    for run in ("stage2", "bc"):
        meta = checkpoint.read_sidecar(report["selected"][run])
        assert meta["selected_on"] == "val" and meta["selection"]["split"] == "val"
        assert set(meta["selection"]["val_success_by_step"]) == {"10", "20"}
    assert set(df["split"]) == {"test"} and df["seed"].between(30000, 39999).all()
    assert set(df[df.model != EXPERT]["checkpoint"]) == set(report["selected"].values())
    val = LabelStore(f"sqlite:///{out / 'results-val.db'}").results()
    assert set(val["split"]) == {"val"} and val["seed"].between(20000, 29999).all()
    assert set(val["model"]) == {"stage2@10", "stage2@20", "bc@10", "bc@20"}
    journal = json.loads((out / "phases.json").read_text())
    assert list(journal) == ["play", "other_tasks", "demos", "stage1", "policies", "select",
                             "test"] and all(p["done"] for p in journal.values())


RATES = {"play_robot_s_per_s": 60.0, "play_session_s": 3.0, "episode_s": 0.5,
         "eval_episode_s": 1.5, "stage1_step_s": 0.3, "train_step_s": 0.2}


def test_the_plan_prices_every_phase_before_anything_runs(tmp_path):
    rows = plan(Experiment(scale="default", out=str(tmp_path / "none")), RATES)
    assert [r.phase for r in rows] == ["play", "other_tasks", "demos", "stage1", "policies",
                                       "select", "test"]
    by = {r.phase: r for r in rows}
    # 1,500 episodes in 60 sessions of 25, each session set up once; 2 workers
    assert by["play"].minutes == pytest.approx((5 * 3600 / 60.0 + 60 * 3.0) / 2 / 60)
    assert by["demos"].minutes == pytest.approx(580 * 0.5 / 2 / 60)  # expert attempts
    n_val = 2 * 3 * 5 * 12  # 2 policies x 3 checkpoints x 5 target tasks x 12 val trials
    assert by["select"].minutes == pytest.approx(n_val * 1.5 / 2 / 60)  # evaluation trials
    per_model = 2 * 5 * 20 + 4 * 24  # the real-world protocol and the SIMPLER four
    assert by["test"].minutes == pytest.approx((2 * 1.5 + 0.5) * per_model / 2 / 60)  # + expert
    assert by["stage1"].minutes == pytest.approx(5000 * 0.3 / 60)  # one process
    assert by["policies"].minutes == pytest.approx(2 * 12000 * 0.2 / 2 / 60)
    assert all(r.state.startswith("0/") or r.state.startswith("to ") for r in rows)
    text = format_plan(rows, RATES)
    assert "total" in text and "train_step_s 0.2" in text
    assert not (tmp_path / "none").exists()  # planning writes nothing


def test_the_plan_prices_only_the_steps_an_interrupted_run_still_needs(tmp_path):
    for exp in (Experiment(scale="default", out=str(tmp_path)),
                Experiment(scale="default", out=str(tmp_path), train_seeds=(0, 1),
                           shared_stage1=True)):
        stage1 = Path(exp.trains()["stage1"].out)
        stage1.mkdir(parents=True, exist_ok=True)
        (stage1 / "resume.json").write_text(json.dumps({"step": 2000}))
        by = {r.phase: r for r in plan(exp, RATES)}
        assert by["stage1"].minutes == pytest.approx(3000 * 0.3 / 60)
        assert by["stage1"].state == "to train (2000/5000 steps done)"
        (stage1 / "resume.json").write_text("{not json")  # unreadable: priced in full
        assert plan(exp, RATES)[3].minutes == pytest.approx(5000 * 0.3 / 60)
        (stage1 / "resume.json").unlink()


STEP_SECONDS = planning._step_seconds  # the real one, also in a spawned worker
STEP_LOG = "TAP_TEST_STEP_LOG"  # folder each timed run writes its process and interval into


def logged_step_seconds(exp, stage, data, out):
    """planning._step_seconds, writing which process ran it and when into $TAP_TEST_STEP_LOG
    (a spawned worker imports this module and inherits the variable)."""
    start = time.time()
    seconds = STEP_SECONDS(exp, stage, data, out)
    record = {"pid": os.getpid(), "start": start, "end": time.time()}
    (Path(os.environ[STEP_LOG]) / f"{out.name}.json").write_text(json.dumps(record))
    return seconds


def test_measured_rates_with_two_workers_time_the_policies_side_by_side(tmp_path, monkeypatch):
    """With 2 workers the Stage 2 / BC step is timed in two single-threaded processes at once
    (as the policies phase trains): two other processes, their runs overlapping in time; the
    rates are positive and nothing is written to `out`."""
    log = tmp_path / "log"
    log.mkdir()
    monkeypatch.setenv(STEP_LOG, str(log))
    monkeypatch.setattr(planning, "_step_seconds", logged_step_seconds)
    exp = Experiment(scale="smoke", out=str(tmp_path / "none"), workers=2)
    rates = measure_rates(exp)
    assert set(rates) == set(RATES)
    # a session's setup is a difference of two timed sessions: 0 where their noise exceeds it
    assert 0 <= rates.pop("play_session_s") < float("inf")
    assert all(0 < v < float("inf") for v in rates.values())
    assert not (tmp_path / "none").exists()
    runs = {p.stem: json.loads(p.read_text()) for p in log.iterdir()}
    assert sorted(runs) == ["bc0", "bc1", "stage1"]  # Stage 1 in this process, BC in two
    assert runs["stage1"]["pid"] == os.getpid()
    pair = [runs["bc0"], runs["bc1"]]
    assert len({r["pid"] for r in pair} | {os.getpid()}) == 3
    assert max(r["start"] for r in pair) < min(r["end"] for r in pair)  # side by side


def test_p_object_overrides_the_scale_for_the_ablation(tmp_path):
    ablation = Experiment(scale="default", out=str(tmp_path / "p0"), p_object=0.0)
    assert ablation.scale_config.p_object == 0.0 and Experiment(scale="default").scale_config.p_object == 0.8
    assert ablation.scale_config.stage2_steps == Experiment(scale="default").scale_config.stage2_steps
    assert plan(ablation, RATES)[0].work.endswith("p_object 0")
    with pytest.raises(ConfigError, match="p_object must be in"):
        Experiment(p_object=1.5)


def test_wilson_interval_matches_the_textbook_values_and_stays_in_0_100():
    low, high = wilson(10, 20)
    assert low == pytest.approx(29.9, abs=0.1) and high == pytest.approx(70.1, abs=0.1)
    assert wilson(0, 20)[0] == 0.0 and wilson(20, 20)[1] == pytest.approx(100.0)


def test_tables_in_the_paper_layouts():
    rows = []
    for model, rate in (("a", 0.5), ("b", 0.25)):
        for task in ("put_spoon_on_towel", "put_carrot_on_plate", "stack_green_on_yellow",
                     "put_eggplant_in_basket"):
            for trial in range(4):
                rows.append(dict(model=model, task=task, scenario="standard", trial=trial,
                                 success=trial < 4 * rate, partial=True))
        for scenario in ("standard", "viewpoint"):
            for trial in range(4):
                rows.append(dict(model=model, task="push_pumpkin_left", scenario=scenario,
                                 trial=trial, success=trial < 4 * rate, partial=False))
    df = pd.DataFrame(rows)
    sim = simpler_table(df).set_index("model")
    assert sim.loc["a", "carrot_entire"] == 50.0 and sim.loc["a", "carrot_partial"] == 100.0
    assert sim.loc["b", "avg_entire"] == 25.0 and sim.loc["b", "avg_all"] == 62.5
    real = real_world_table(df)
    row = real[(real.task == "push_pumpkin_left") & (real.scenario == "viewpoint")
               & (real.model == "a")].iloc[0]
    assert row.rate == 50.0 and row.trials == 4 and row.ci_low < 50 < row.ci_high


def test_identical_initial_states_across_models(tmp_path):
    cfg = EvalConfig(models={"x": EXPERT, "y": EXPERT}, tasks=["push_pumpkin_left"],
                     scenarios=["standard", "distractors"], trials=5)
    jobs = plan_jobs(cfg)
    by_model = {m: [(j.task, j.scenario, j.trial, j.seed, str(j.perturbation)) for j in jobs
                    if j.model == m] for m in ("x", "y")}
    assert by_model["x"] == by_model["y"] and len(by_model["x"]) == 10
    assert len({j.uid for j in jobs}) == 10  # same checkpoint: same uid, evaluated once


def test_bad_evaluation_requests(tmp_path):
    with pytest.raises(ConfigError, match="unknown tasks"):
        EvalConfig(models={"e": EXPERT}, tasks=["fly_away"])
    with pytest.raises(ConfigError, match="unknown scenarios"):
        EvalConfig(models={"e": EXPERT}, tasks=["push_pumpkin_left"], scenarios=["mars"])
    with pytest.raises(ConfigError, match="no checkpoint"):
        EvalConfig(models={"m": str(tmp_path / "missing.safetensors")},
                   tasks=["push_pumpkin_left"])
    with pytest.raises(ConfigError, match="two models"):
        parse_models(["a/final.safetensors", "a/final.safetensors"])


def test_a_model_name_may_carry_a_training_seed(tmp_path):
    ck = tmp_path / "run" / "final.safetensors"
    ck.parent.mkdir()
    ck.touch()
    assert parse_models([f"tap_stage2@seed1={ck}"]) == {"tap_stage2@seed1": str(ck)}
    # only seeded_name's tag: any other "@" leaves the spec unnamed, and so a path
    with pytest.raises(ConfigError, match="no checkpoint"):
        EvalConfig(models=parse_models([f"tap@home={ck}"]), tasks=["push_pumpkin_left"])


def test_evaluate_cli_stores_rows_and_resumes(tmp_path, capsys):
    store = f"sqlite:///{tmp_path / 'r.db'}"
    argv = ["evaluate", "--checkpoint", "expert", "--tasks", "push_pumpkin_left",
            "--trials", "2", "--workers", "1", "--store", store, "--keep-videos", "all"]
    assert main(argv) == 0
    assert "Real-world layout" in capsys.readouterr().out
    df = LabelStore(store).results()
    assert len(df) == 2 and df["success"].all()
    for _, row in df.iterrows():
        assert (tmp_path / row["video"]).is_file() and (tmp_path / row["trace"]).is_file()
        poses = row["extras.final_poses"]
        trace = np.load(tmp_path / row["trace"])
        assert trace is not None and "pumpkin" in poses
    assert main(argv) == 0
    assert "2 already in the store, 0 to run" in capsys.readouterr().out
    assert len(LabelStore(store).results()) == 2


@pytest.mark.slow
def test_stage2_and_bc_train_side_by_side_as_they_would_one_after_the_other(square_data, tmp_path):
    def plans(root):
        common = dict(stage="behavior_cloning", data=[str(square_data)], steps=6, batch_size=4,
                      eval_every=3, model=SMALL_MODEL)
        return {"stage2": TrainConfig(out=str(root / "a"), seed=1, **common),
                "bc": TrainConfig(out=str(root / "b"), seed=2, **common)}

    side_by_side, in_turn = Experiment(out=str(tmp_path / "p")), Experiment(out=str(tmp_path / "s"))
    phases.train_all(side_by_side, plans(tmp_path / "p"), workers=2)
    phases.train_all(in_turn, plans(tmp_path / "s"), workers=1)
    assert set(side_by_side.timings) == set(in_turn.timings) == {"train.stage2", "train.bc"}
    for run in ("a", "b"):
        got = checkpoint.load(tmp_path / "p" / run / "final.safetensors").state_dict()
        want = checkpoint.load(tmp_path / "s" / run / "final.safetensors").state_dict()
        for name, tensor in want.items():
            np.testing.assert_allclose(got[name].numpy(), tensor.numpy(), atol=1e-6, err_msg=name)
    # a finished plan is not trained again
    again = Experiment(out=str(tmp_path / "p"))
    phases.train_all(again, plans(tmp_path / "p"), workers=2)
    assert again.timings == {}


def test_tap_experiment_plan_prints_the_phases_and_runs_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(experiment, "measure_rates", lambda exp: RATES)
    monkeypatch.setattr(experiment, "run_experiment", lambda exp: pytest.fail("--plan must not run"))
    out = tmp_path / "exp"
    assert main(["experiment", "--plan", "--scale", "default", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    for phase in experiment.PHASES:
        assert phase in printed
    assert "0/1500 episodes" in printed and "stage1_step_s 0.3" in printed
    assert not out.exists()


def test_a_run_folder_refuses_another_recipe_before_anything_runs(tmp_path, monkeypatch,
                                                                  capsys):
    """A run folder records its recipe (scale settings, data seed, shared Stage 1) on its
    first run; resuming, pricing or exporting it with another is refused, by name, before
    anything is measured or written. Options that only add work pass, and a folder made
    before recipe.json is checked against its experiment.json."""

    out = tmp_path / "exp"
    made = Experiment(scale="scarce", out=str(out), train_seeds=(0, 1), shared_stage1=True)
    experiment.check_recipe(made, record=True)
    recorded = json.loads((out / experiment.RECIPE_FILE).read_text())
    assert recorded["scale"] == "scarce" and recorded["scale_config"]["real_world_demos"] == 25
    experiment.check_recipe(Experiment(scale="scarce", out=str(out), train_seeds=(0, 1, 2),
                                       shared_stage1=True, phi_only=True, grounding=True))
    for changed, named in (({"scale": "default"}, "real_world_demos 25 (asked: 200)"),
                           ({"seed": 1}, "seed 0 (asked: 1)"),
                           ({"p_object": 0.0}, "p_object 0.8 (asked: 0.0)"),
                           ({"shared_stage1": False}, "shared_stage1 True (asked: False)")):
        other = Experiment(**{"scale": "scarce", "out": str(out), "train_seeds": (0, 1),
                              "shared_stage1": True} | changed)
        with pytest.raises(ConfigError, match=re.escape(named)):
            experiment.check_recipe(other)
    monkeypatch.setattr(experiment, "measure_rates", lambda e: pytest.fail("measured"))
    capsys.readouterr()
    assert main(["experiment", "--plan", "--scale", "default", "--out", str(out),
                 "--train-seeds", "0", "1", "--shared-stage1"]) == 2
    assert "was made with another recipe: scale 'scarce'" in capsys.readouterr().err
    assert main(["experiment", "--export-only", "--export-fixtures", str(tmp_path / "fx"),
                 "--scale", "scarce", "--out", str(out), "--train-seeds", "0", "1"]) == 2
    assert "shared_stage1 True (asked: False)" in capsys.readouterr().err
    assert not (tmp_path / "fx").exists()
    # a folder made before recipe.json: its experiment.json's fields
    old = tmp_path / "old"
    old.mkdir()
    (old / "experiment.json").write_text(json.dumps({
        "scale": "smoke", "seed": 0, "scale_config": asdict(experiment.SCALES["smoke"])}))
    experiment.check_recipe(Experiment(scale="smoke", out=str(old)))
    with pytest.raises(ConfigError, match="stage1_steps 20"):
        experiment.check_recipe(Experiment(scale="default", out=str(old)))
    (old / experiment.RECIPE_FILE).write_text("{not json")
    with pytest.raises(ConfigError, match="not readable JSON"):
        experiment.check_recipe(Experiment(scale="smoke", out=str(old)))
    (old / experiment.RECIPE_FILE).write_text("[]")
    with pytest.raises(ConfigError, match="records no experiment recipe"):
        experiment.check_recipe(Experiment(scale="smoke", out=str(old)))


def test_candidates_are_keyed_by_the_step_their_checkpoint_was_saved_at(tmp_path):
    for step in (1000, 2000):
        (tmp_path / f"step-{step:08d}.safetensors").write_bytes(b"")
    (tmp_path / "final.safetensors").write_bytes(b"")
    final, at = tmp_path / "final.safetensors", tmp_path / "step-00001000.safetensors"
    # 3000 steps at 25/50/100%: 750 has nothing saved below it, so it is the final one
    assert phases.candidates(tmp_path, 3000, (0.25, 0.5, 1.0)) == {1000: at, 3000: final}
    assert phases.candidates(tmp_path, 1500, (0.25, 0.5, 1.0)) == {1500: final}  # 375, 750: none
    assert phases.candidates(tmp_path, 2000, (0.5, 1.0)) == {1000: at, 2000: final}  # not step-2000


def test_selection_reads_rows_stored_under_other_names(tmp_path, monkeypatch):
    """Val rows of the same weights stored earlier under another name (the uid names the
    weights) still count for the candidate they are now."""

    run = tmp_path / "runs" / "bc"
    tiny_checkpoint(run / "step-00000010", seed=1)
    tiny_checkpoint(run / "final", seed=2)
    monkeypatch.setattr(phases, "evaluate",
                        lambda cfg: runner.evaluate(cfg, progress=False, execute=_fake_execute))
    exp = Experiment(scale="smoke", out=str(tmp_path), workers=1)
    store = exp.store_url("val")
    runner.evaluate(EvalConfig(models={"old@5": str(run / "final.safetensors")},
                               tasks=list(experiment.TARGET_TASKS), scenarios=["standard"],
                               trials=exp.scale_config.val_trials, split="val", store_url=store),
                    progress=False, execute=_fake_execute)
    chosen = phases.select(exp, {"bc": run}, 20)
    meta = checkpoint.read_sidecar(chosen["bc"])
    assert meta["selection"]["val_success_by_step"] == {"10": 1.0, "20": 1.0}
    assert meta["selection"]["step"] == 20  # the tie goes to the later step


# ----------------------------------------------------------------------------- training seeds
def _fake_evaluation(monkeypatch):
    """The experiment's evaluations store rows without simulating (the policies' outcomes
    drawn from each episode's uid, the expert's all successes)."""

    def execute(jobs, out_dir, cfg, should_stop):
        for j in jobs:
            yield dict(uid=j.uid, model=j.model, checkpoint=j.checkpoint, task=j.task,
                       scenario=j.scenario, seed=j.seed, trial=j.trial,
                       success=j.model == EXPERT or int(j.uid[:4], 16) % 3 == 0, partial=True,
                       steps=3, instruction="i", extras={})

    monkeypatch.setattr(phases, "evaluate",
                        lambda cfg: runner.evaluate(cfg, progress=False, execute=execute))


@pytest.mark.slow
def test_two_training_seeds_train_select_and_test_each_arm_per_seed(tmp_path, monkeypatch,
                                                                     capsys):
    """--train-seeds 0 1 at smoke scale (evaluation faked, 4 training steps): killed in the
    policies phase after seed 0's runs, a second run keeps them and trains seed 1's; each
    seed's runs in runs/seed<N>/, each Stage 2 from its own seed's Stage 1, every seed selected
    on val and tested on the same test seeds, rows named <model>@seed<N>."""

    monkeypatch.setitem(experiment.SCALES, "smoke", replace(
        experiment.SCALES["smoke"], stage1_steps=4, stage2_steps=4, eval_every=2))
    _fake_evaluation(monkeypatch)
    out = tmp_path / "exp"
    exp = Experiment(scale="smoke", out=str(out), workers=1, train_seeds=(0, 1))
    train_all = phases.train_all

    def killed_at_seed1_policies(e, plans, workers):
        if any(n.endswith("@seed1") and not n.startswith("stage1") for n in plans):
            raise KeyboardInterrupt
        return train_all(e, plans, workers)

    monkeypatch.setattr(phases, "train_all", killed_at_seed1_policies)
    with pytest.raises(KeyboardInterrupt):
        experiment.run_experiment(exp)
    runs = out / "runs"
    seed0 = {run: (runs / "seed0" / run / "final.safetensors").stat().st_mtime_ns
             for run in ("stage1", "stage2", "bc")}
    assert not (runs / "seed1" / "stage2" / "final.safetensors").exists()
    assert not (runs / "stage1").exists()  # the single-seed layout is not used
    by = {r.phase: r for r in experiment.plan(exp, RATES)}
    assert by["stage1"].minutes == 0 and by["stage1"].state == "2/2 seeds done"
    assert by["policies"].state == "2/4 runs done"
    assert by["policies"].minutes == pytest.approx(2 * 4 * 0.2 / 60)  # 2 runs, 1 worker
    monkeypatch.setattr(phases, "train_all", train_all)
    assert main(["experiment", "--scale", "smoke", "--out", str(out), "--workers", "1",
                 "--train-seeds", "0", "1"]) == 0
    assert {run: (runs / "seed0" / run / "final.safetensors").stat().st_mtime_ns
            for run in seed0} == seed0  # seed 0's runs were not trained again
    report = json.loads((out / "experiment.json").read_text())
    assert report["train_seeds"] == [0, 1] and report["seed"] == 0
    assert set(report["checkpoints"]) == {f"{r}@seed{s}" for r in ("stage1", "stage2", "bc")
                                          for s in (0, 1)}
    data = set()
    for s in (0, 1):
        s1 = checkpoint.read_sidecar(runs / f"seed{s}" / "stage1" / "final.safetensors")
        s2 = checkpoint.read_sidecar(report["selected"][f"stage2@seed{s}"])
        bc = checkpoint.read_sidecar(report["selected"][f"bc@seed{s}"])
        assert s2["provenance"]["train_config"]["init_from"] == str(
            runs / f"seed{s}" / "stage1" / "final.safetensors")
        assert bc["provenance"]["train_config"]["init_from"] is None
        assert {m["provenance"]["train_config"]["seed"] for m in (s1, s2, bc)} == {s}
        assert s2["selected_on"] == bc["selected_on"] == "val"
        assert set(s2["selection"]["val_success_by_step"]) == {"2", "4"}
        # the same episodes (which of them are held out for validation is the seed's draw)
        data.add(json.dumps([{k: m["provenance"]["data"][k] for k in
                              ("roots", "episodes", "transitions")} for m in (s1, s2, bc)]))
        val = LabelStore(f"sqlite:///{out / f'results-val-seed{s}.db'}").results()
        assert set(val["model"]) == {"stage2@2", "stage2@4", "bc@2", "bc@4"}
        assert set(val["split"]) == {"val"}
    assert len(data) == 1  # the data phases are shared by the seeds
    df = LabelStore(f"sqlite:///{out / 'results.db'}").results()
    assert set(df["model"]) == {"tap_stage2@seed0", "standard_bc@seed0", "tap_stage2@seed1",
                                "standard_bc@seed1", EXPERT}
    episodes = df.groupby("model").apply(
        lambda g: tuple(sorted(zip(g.task, g.scenario, g.seed, strict=True))))
    assert len(set(episodes)) == 1 and set(df["split"]) == {"test"}  # the same test seeds
    summary = pd.read_csv(out / "seeds.csv")
    avg = summary[summary.metric == "simpler_avg_all"].set_index("model")
    assert avg.loc["tap_stage2", "seeds"] == 2 and avg.loc[EXPERT, "seeds"] == 1
    paired = pd.read_csv(out / "paired.csv")
    assert set(paired["train_seed"].astype(str)) == {"0", "1", "pooled"}
    pooled = paired[paired.train_seed.astype(str) == "pooled"]
    assert (pooled["pairs"] == 2 * paired[paired.train_seed.astype(str) == "0"]["pairs"]
            .to_numpy()).all()
    assert "Across training seeds" in capsys.readouterr().out
    journal = json.loads((out / "phases.json").read_text())
    assert all(p["done"] for p in journal.values())
    assert journal["test"]["train_seeds"] == [0, 1] and "train_seeds" not in journal["play"]
    # a third seed is priced alone: its Stage 1, its two runs, its selection and test
    more = {r.phase: r for r in experiment.plan(
        replace(exp, train_seeds=(0, 1, 2)), RATES)}
    assert more["stage1"].state == "2/3 seeds done"
    assert more["stage1"].minutes == pytest.approx(4 * 0.3 / 60)
    assert more["policies"].state == "4/6 runs done" and more["select"].state == "2/3 seeds done"
    assert more["test"].state == "2/3 seeds done" and more["play"].minutes == 0
    # the fixtures hold one training run: a seeded run exports its seed tables alone (not a
    # grounding table the folder holds from an earlier --grounding run)
    (out / "grounding.csv").write_text("stale\n")
    assert main(["experiment", "--scale", "smoke", "--out", str(out), "--train-seeds", "0",
                 "1", "--export-fixtures", str(tmp_path / "fx"), "--export-only"]) == 0
    exported = tmp_path / "fx" / "comparisons" / "seeds" / out.name  # one folder per run
    assert sorted(p.relative_to(tmp_path / "fx").as_posix()
                  for p in (tmp_path / "fx").rglob("*") if p.is_file()) == [
        f"comparisons/seeds/{out.name}/{f}" for f in ("episodes.csv", "paired.csv",
                                                       "seeds.csv", "seeds.json")]
    assert (exported / "seeds.csv").read_bytes() == (out / "seeds.csv").read_bytes()
    # every test episode the tables count, which give those tables again
    episodes = pd.read_csv(exported / "episodes.csv")
    assert len(episodes) == len(LabelStore(f"sqlite:///{out / 'results.db'}").results())
    pd.testing.assert_frame_equal(seed_summary(episodes.assign(split="test")).round(6),
                                  pd.read_csv(out / "seeds.csv").round(6))
    run = json.loads((exported / "seeds.json").read_text())
    assert run["train_seeds"] == [0, 1] and run["real_world_demos"] == exp.scale_config.real_world_demos
    assert run["arms"] == ["tap_stage2", "standard_bc"] and run["shared_stage1"] is False
    # each seed's Stage 1, trained to the scale's steps (no R² rule), with its weights' digest
    assert run["stage1_until_r2"] is None and run["stage1_trained_steps"] == [4, 4]
    assert len(run["stage1_sha256"]) == 2
    assert (run["data_seed"], run["p_object"]) == (0, exp.scale_config.p_object)
    # pooled into a run of the same recipe exported before with seeds 5 and 6 (here: this
    # run's tables with its seeds renamed), not a folder of its own
    earlier = exported.with_name("earlier")
    earlier.mkdir()
    (earlier / "seeds.csv").write_text((exported / "seeds.csv").read_text().replace(
        '""0"":', '""5"":').replace('""1"":', '""6"":'))
    renamed = pd.read_csv(exported / "paired.csv").replace({"train_seed": {"0": "5", "1": "6"}})
    renamed.to_csv(earlier / "paired.csv", index=False)
    (earlier / "seeds.json").write_text(json.dumps(run | {"train_seeds": [5, 6]}))
    episodes.assign(model=episodes.model.str.replace("@seed0", "@seed5").str.replace(
        "@seed1", "@seed6")).to_csv(earlier / "episodes.csv", index=False)
    shutil.rmtree(exported)
    capsys.readouterr()
    assert main(["experiment", "--scale", "smoke", "--out", str(out), "--train-seeds", "0", "1",
                 "--export-fixtures", str(tmp_path / "fx"), "--export-only", "--pool-with",
                 "../nowhere"]) == 2
    assert "--pool-with '../nowhere': no exported seed run" in capsys.readouterr().err
    assert main(["experiment", "--scale", "smoke", "--out", str(out), "--train-seeds", "0",
                 "1", "--export-fixtures", str(tmp_path / "fx"), "--export-only",
                 "--pool-with", "earlier"]) == 0
    assert sorted(p.name for p in exported.parent.iterdir()) == ["earlier"]
    assert sorted(p.name for p in (earlier / "parts").iterdir()) == ["earlier", out.name]
    pooled = json.loads((earlier / "seeds.json").read_text())
    assert pooled["train_seeds"] == [0, 1, 5, 6]
    assert pooled["pooled_from"] == {"earlier": [5, 6], out.name: [0, 1]}
    seeds = pd.read_csv(earlier / "seeds.csv")
    assert set(seeds[seeds.model == "tap_stage2"]["seeds"]) == {4}
    assert "simpler_avg_all" in set(seeds.metric)  # pooled from both parts' episodes
    assert len(pd.read_csv(earlier / "episodes.csv")) == 2 * len(episodes) - (
        episodes.model == "expert").sum()
    assert main(["experiment", "--scale", "smoke", "--out", str(out), "--pool-with",
                 "earlier"]) == 2
    assert "--pool-with pools the seed tables of an export" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="--compare azimuth"):
        experiment.azimuth_curve(exp)


def test_the_r2_scale_trains_stage1_until_its_rule_with_the_steps_as_the_bound(tmp_path):
    exp = Experiment(scale="scarce_r2", out=str(tmp_path / "none"), train_seeds=(0, 1, 2),
                     shared_stage1=True, phi_only=True)
    stage1 = exp.seeded_trains()["stage1"]
    assert (stage1.until_r2, stage1.steps, stage1.eval_every) == (0.8, 40000, 1000)
    scarce = Experiment(scale="scarce", out=str(tmp_path / "none"), train_seeds=(0, 1, 2),
                        shared_stage1=True, phi_only=True)
    for name, cfg in exp.seeded_trains().items():  # the rest is the scarce scale's recipe
        if name != "stage1":
            assert cfg == scarce.seeded_trains()[name]
    assert scarce.seeded_trains()["stage1"].until_r2 is None
    by = {r.phase: r for r in plan(exp, RATES)}
    assert "until dx, dy, dz R² >= 0.8, at most 40000 steps" in by["stage1"].work
    assert by["stage1"].minutes == pytest.approx(40000 * 0.3 / 60)  # priced at the bound
    assert SCALES["scarce"].stage1 == {}  # the scarce scale itself is unchanged


def test_the_plan_of_several_training_seeds_prices_every_seed(tmp_path):
    rates = RATES | {"stage1_pair_step_s": 0.4}
    exp = Experiment(scale="default", out=str(tmp_path / "none"), train_seeds=(0, 1, 2))
    by = {r.phase: r for r in plan(exp, rates)}
    single = {r.phase: r for r in plan(Experiment(scale="default", out=str(tmp_path)), rates)}
    for phase in ("play", "other_tasks", "demos"):  # shared by the seeds
        assert by[phase].minutes == single[phase].minutes
    # two Stage 1 side by side, the third alone in one process
    assert by["stage1"].minutes == pytest.approx((0.4 + 0.3) * 5000 / 60)
    assert by["policies"].minutes == pytest.approx(3 * single["policies"].minutes)
    assert by["select"].minutes == pytest.approx(3 * single["select"].minutes)
    per_model = 2 * 5 * 20 + 4 * 24  # 6 policies and one expert, the expert at its own rate
    assert by["test"].minutes == pytest.approx((6 * 1.5 + 0.5) * per_model / 2 / 60)
    assert by["test"].work.endswith("(7 models)") and by["stage1"].state == "0/3 seeds done"
    # without a measured pair rate a pair is priced as one process
    no_pair = {r.phase: r for r in plan(exp, RATES)}
    assert no_pair["stage1"].minutes == pytest.approx(2 * 0.3 * 5000 / 60)
    assert "stage1_pair_step_s 0.4" in format_plan(list(by.values()), rates)
    assert not (tmp_path / "none").exists()
    # an arm added to a finished run: only its val and test episodes are priced
    done = Experiment(scale="default", out=str(tmp_path / "done"), train_seeds=(0, 1, 2))
    for t in done.train_seeds:
        for run in done.policies:
            out = Path(done.trains(t)[run].out)
            out.mkdir(parents=True)
            (out / "selected.json").write_text("{}")
    journal = {"test": {"seconds": 1.0, "done": True, "train_seeds": [0, 1, 2]}}
    (tmp_path / "done" / "phases.json").write_text(json.dumps(journal))  # before "models"
    assert {r.phase: r.minutes for r in plan(done, rates)}["test"] == 0
    added = Experiment(scale="default", out=str(tmp_path / "done"), train_seeds=(0, 1, 2),
                       phi_only=True)
    more = {r.phase: r for r in plan(added, rates)}
    # the phi-only arm's 3 models, no expert
    assert more["test"].minutes == pytest.approx(3 * 1.5 * per_model / 2 / 60)
    assert more["select"].minutes == pytest.approx(1.5 * single["select"].minutes)
    assert more["select"].state == more["test"].state == "0/3 seeds done"
    journal["test"]["models"] = [f"{arm}@seed{t}" for t in (0, 1, 2)
                                 for arm in added.policies.values()]
    (tmp_path / "done" / "phases.json").write_text(json.dumps(journal))
    tested = {r.phase: r for r in plan(added, rates)}["test"]
    assert tested.minutes == 0 and tested.state == "3/3 seeds done"


def test_training_seeds_layout_and_names(tmp_path, monkeypatch):
    """Each seed's runs in runs/seed<N>/, trained with that seed; missing runs trained two at
    a time with 2 workers, finished ones skipped; bad seed lists refused."""

    exp = Experiment(scale="smoke", out=str(tmp_path), train_seeds=(3, 5))
    plans = exp.seeded_trains()
    assert list(plans) == [f"{r}@seed{s}" for s in (3, 5) for r in ("stage1", "stage2", "bc")]
    assert plans["stage2@seed5"].out == str(tmp_path / "runs" / "seed5" / "stage2")
    assert plans["stage2@seed5"].init_from == str(
        tmp_path / "runs" / "seed5" / "stage1" / "final.safetensors")
    assert {plans[f"{r}@seed5"].seed for r in ("stage1", "stage2", "bc")} == {5}
    assert Experiment(scale="smoke", out=str(tmp_path)).trains()["bc"].out == str(
        tmp_path / "runs" / "bc")  # the single-seed layout is today's
    assert phases.tested_models(exp, {f"{r}@seed{s}": f"{r}{s}" for s in (3, 5)
                                          for r in ("stage2", "bc")}) == {
        "tap_stage2@seed3": "stage23", "standard_bc@seed3": "bc3", "tap_stage2@seed5": "stage25",
        "standard_bc@seed5": "bc5", EXPERT: EXPERT}
    chunks = []
    monkeypatch.setattr(phases, "train_all",
                        lambda e, p, workers: chunks.append((list(p), workers)))
    done = tmp_path / "runs" / "seed3" / "stage2"
    done.mkdir(parents=True)
    (done / "final.safetensors").write_bytes(b"")
    phases.train_policies(exp)
    assert chunks == [(["bc@seed3", "stage2@seed5"], 2), (["bc@seed5"], 2)]
    chunks.clear()
    phases.train_stage1(replace(exp, workers=1))
    assert chunks == [(["stage1@seed3"], 1), (["stage1@seed5"], 1)]
    for bad in ((), (1, 1), (-1,)):
        with pytest.raises(ConfigError, match="train_seeds"):
            Experiment(train_seeds=bad)


def test_the_phi_only_arm_and_a_shared_stage1_change_only_what_they_name(tmp_path, monkeypatch):
    """--phi-only adds TAP from Stage 1's phi alone (tested as tap_phi_only); --shared-stage1
    trains one Stage 1 (of --seed) that every seed's Stage 2 starts from."""

    exp = Experiment(scale="smoke", out=str(tmp_path), train_seeds=(1, 2), phi_only=True,
                     shared_stage1=True, seed=7)
    plans = exp.seeded_trains()
    assert list(plans) == ["stage1"] + [f"{r}@seed{s}" for s in (1, 2)
                                        for r in ("stage2", "bc", "stage2_phi")]
    stage1 = str(tmp_path / "runs" / "stage1" / "final.safetensors")
    assert plans["stage1"].seed == 7 and plans["stage1"].out == str(tmp_path / "runs" / "stage1")
    for s in (1, 2):
        phi = plans[f"stage2_phi@seed{s}"]
        assert phi.init_from == plans[f"stage2@seed{s}"].init_from == stage1
        assert phi.reinit == ("f_theta", "head") and phi.seed == s
        assert plans[f"stage2@seed{s}"].reinit == () and plans[f"bc@seed{s}"].init_from is None
    assert set(phases.tested_models(exp, {n: n for n in plans})) == {
        f"{m}@seed{s}" for s in (1, 2) for m in ("tap_stage2", "standard_bc", "tap_phi_only")
    } | {EXPERT}
    chunks = []
    monkeypatch.setattr(phases, "train_all",
                        lambda e, p, workers: chunks.append(list(p)))
    phases.train_stage1(exp)
    assert chunks == [["stage1"]]
    by = {r.phase: r for r in experiment.plan(exp, RATES)}
    assert by["stage1"].state == "to train" and by["policies"].state == "0/6 runs done"
    assert by["test"].work.endswith("(7 models)")
    single = Experiment(scale="smoke", out=str(tmp_path / "one"))
    assert "stage2_phi" not in single.trains() and single.trains()["stage1"].seed == 0
    with pytest.raises(ConfigError, match="shared_stage1"):
        Experiment(shared_stage1=True)


def test_grounding_collects_shared_table_demos_and_tests_there_too(tmp_path, monkeypatch):
    exp = Experiment(scale="smoke", out=str(tmp_path), grounding=True)
    assert exp.demo_tasks == experiment.TARGET_TASKS + tuple(SHARED_SCENE)
    collected = []
    monkeypatch.setattr(phases, "collect_expert",
                        lambda task, n, *a, **k: collected.append((task, n)) or {})
    phases.collect_demos(exp)
    assert [t for t, _ in collected] == list(exp.demo_tasks)
    assert dict(collected)["shared_put_spoon_on_towel"] == exp.scale_config.simpler_demos
    plain = {r.phase: r for r in experiment.plan(Experiment(scale="smoke", out=str(tmp_path)),
                                                 RATES)}
    both = {r.phase: r for r in experiment.plan(exp, RATES)}
    extra = len(SHARED_SCENE) * exp.scale_config.simpler_trials * 3  # 3 models
    assert both["test"].work == f"{int(plain['test'].work.split()[0]) + extra} test episodes " \
                                "(3 models)"
