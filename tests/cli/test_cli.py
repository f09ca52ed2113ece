"""The `tap` command line: every subcommand's help and flags, and for a representative argv the
config object each subcommand hands to the library (library entry points are test doubles)."""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pandas as pd
import pytest

from tap_core.cli import main
from tap_core.data.play import PlayConfig
from tap_core.evaluation.protocol import REAL_WORLD_TASKS, EvalConfig
from tap_core.experiment import Experiment
from tap_core.scaling.budget_sweep import SweepConfig
from tap_core.train import TrainConfig

REPO = Path(__file__).resolve().parents[2]

# every command and nested command, with the flags its --help must list
HELP = {
    ("train",): ["--stage", "--data", "--init-from", "--steps", "--out", "--batch-size", "--lr",
                 "--seed", "--eval-every", "--val-fraction", "--resume", "--bf16",
                 "--freeze-encoder", "--augment", "--model-config", "--until-r2",
                 "inverse_dynamics", "behavior_cloning"],
    ("evaluate",): ["--checkpoint", "--tasks", "--scenarios", "--trials", "--workers", "--seed",
                    "--split", "--store", "--video-dir", "--keep-videos", "--sweep", "--ray"],
    ("experiment",): ["--scale", "--out", "--workers", "--seed", "--export-fixtures", "--train-seeds",
                      "--export-only", "smoke", "default"],
    ("report",): ["--store", "--paper", "--split"],
    ("bench",): ["--json", "--only", "--quick", "--workers"],
    ("traces",): ["--store", "--dry-run", "--reevaluate"],
    ("probe",): ["--episodes", "--out", "--max-episodes", "--boot", "--reference"],
    ("evaluate-stage1",): ["--data", "--episodes", "--write-sidecar", "--csv", "--json",
                           "--data-command"],
    ("collect",): ["play", "expert"],
    ("collect", "play"): ["--hours", "--out", "--workers", "--seed", "--reset-every"],
    ("collect", "expert"): ["--task", "--episodes", "--out", "--scenario", "--seed", "--noise",
                            "--source", "--workers", "--keep-failed", "--max-attempts",
                            "other_task"],
    ("figures",): ["attention"],
    ("figures", "attention"): ["--stage1", "--stage2", "--bc", "--episodes", "--frames",
                               "--max-episodes", "--target", "--method", "--layer",
                               "--smoothgrad", "--normalisation", "--out", "--video", "--rrd"],
    ("labels",): ["import", "export", "stats"],
    ("labels", "import"): ["--metadata", "--store"],
    ("labels", "export"): ["--format", "--out", "--store", "--all"],
    ("labels", "stats"): ["--store", "--json"],
    ("sweep",): ["--stage1-steps", "--stage2-steps", "--data-play", "--data-expert", "--out",
                 "--trials", "--tasks", "--scenario", "--workers", "--seed", "--csv",
                 "--keep-videos", "--set"],
}


def call(argv: list[str], capsys) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of `tap ARGV`, whether main returns or exits."""
    try:
        code = main(argv)
    except SystemExit as stop:
        code = stop.code if isinstance(stop.code, int) else 1
    out = capsys.readouterr()
    return code, out.out, out.err


def patch(monkeypatch, modules: tuple[str, ...], name: str, value) -> None:
    """Set `name` to `value` in each of the modules (imported by name)."""
    import importlib

    for module in modules:
        monkeypatch.setattr(importlib.import_module(module), name, value, raising=False)


def capture(monkeypatch, where: list[tuple[str, str]], result=None) -> list[dict]:
    """Replace the function `module:name` (in every module listed) by a recorder of its bound
    arguments; returns the list the calls land in."""
    import importlib

    calls: list[dict] = []
    real = getattr(importlib.import_module(where[0][0]), where[0][1])
    sig = inspect.signature(real)

    def fake(*args, **kwargs):
        calls.append(dict(sig.bind(*args, **kwargs).arguments))
        return result() if callable(result) else result

    for module, name in where:
        monkeypatch.setattr(importlib.import_module(module), name, fake, raising=False)
    return calls


@pytest.fixture(autouse=True)
def _wide_terminal(monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")  # help text not wrapped mid-flag


@pytest.mark.parametrize("cmd", list(HELP), ids=" ".join)
def test_help_lists_every_flag(cmd, capsys):
    code, out, _ = call([*cmd, "--help"], capsys)
    assert code == 0
    missing = [flag for flag in HELP[cmd] if flag not in out]
    assert missing == [], out


def test_top_level_help_lists_commands(capsys):
    code, out, _ = call(["--help"], capsys)
    assert code == 0
    for name in ("train", "evaluate", "experiment", "report", "bench", "collect", "figures",
                 "labels", "sweep"):
        assert name in out


def test_unknown_command_and_bad_choice_exit_2(capsys):
    assert call(["fly"], capsys)[0] == 2
    code, _, err = call(["train", "--stage", "fly", "--data", "d", "--out", "o"], capsys)
    assert code == 2 and "fly" in err


def test_train_hands_over_train_config(monkeypatch, capsys):
    calls = capture(monkeypatch, [("tap_core.train", "train"), ("tap_core.cli.train", "train")],
                    result="runs/x/final.safetensors")
    argv = ["train", "--stage", "behavior_cloning", "--data", "d1", "d2", "--out", "o",
            "--steps", "10", "--batch-size", "8", "--lr", "0.01", "--seed", "3",
            "--eval-every", "5", "--val-fraction", "0.2", "--resume", "--bf16", "--augment",
            "--init-from", "s1.safetensors", "--model-config", '{"d_model": 96}']
    code, out, _ = call(argv, capsys)
    assert code == 0 and "final checkpoint: runs/x/final.safetensors" in out
    assert calls[0]["cfg"] == TrainConfig(
        stage="behavior_cloning", data=["d1", "d2"], out="o", steps=10, batch_size=8, lr=0.01,
        seed=3, eval_every=5, val_fraction=0.2, resume=True, bf16=True, augment=True,
        init_from="s1.safetensors", model={"d_model": 96})
    call(["train", "--stage", "inverse_dynamics", "--data", "d", "--out", "o",
          "--freeze-encoder"], capsys)
    assert calls[1]["cfg"] == TrainConfig(stage="inverse_dynamics", data=["d"], out="o",
                                          freeze_encoder=True)


def test_config_error_is_one_line_and_exit_2(monkeypatch, capsys):
    capture(monkeypatch, [("tap_core.train", "train"), ("tap_core.cli.train", "train")])
    code, _, err = call(["train", "--stage", "behavior_cloning", "--data", "d", "--out", "o",
                         "--freeze-encoder"], capsys)
    assert code == 2
    assert err.strip() == ("tap train: error: freeze_encoder is a Stage 1 (inverse_dynamics) "
                           "option")


def _checkpoints(tmp_path: Path) -> tuple[str, str]:
    a, b = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    a.write_bytes(b"")
    b.write_bytes(b"")
    return str(a), str(b)


def _no_tables(monkeypatch):
    patch(monkeypatch, ("tap_core.evaluation.tables", "tap_core.cli.evaluate"), "format_tables",
          lambda df: "TABLES")


def test_evaluate_hands_over_eval_config(monkeypatch, capsys, tmp_path):
    a, b = _checkpoints(tmp_path)
    calls = capture(monkeypatch, [("tap_core.evaluation.runner", "evaluate"),
                                  ("tap_core.cli.evaluate", "evaluate")], result=pd.DataFrame)
    _no_tables(monkeypatch)
    argv = ["evaluate", "--checkpoint", f"tap={a}", f"bc={b}", "expert", "--tasks",
            "put_carrot_on_plate", "--scenarios", "standard", "viewpoint", "--trials", "3",
            "--workers", "1", "--seed", "5", "--store", "sqlite:///x.db", "--video-dir", "v",
            "--keep-videos", "all"]
    code, out, _ = call(argv, capsys)
    assert code == 0 and "TABLES" in out
    assert calls[0]["cfg"] == EvalConfig(
        models={"tap": a, "bc": b, "expert": "expert"}, tasks=["put_carrot_on_plate"],
        scenarios=["standard", "viewpoint"], trials=3, workers=1, seed=5,
        store_url="sqlite:///x.db", video_dir="v", keep_videos="all")
    call(["evaluate", "--checkpoint", a], capsys)
    assert calls[1]["cfg"] == EvalConfig(models={"a": a}, tasks=list(REAL_WORLD_TASKS))


def test_evaluate_split_and_seed_offset(monkeypatch, capsys, tmp_path):
    calls = capture(monkeypatch, [("tap_core.evaluation.runner", "evaluate"),
                                  ("tap_core.cli.evaluate", "evaluate")], result=pd.DataFrame)
    _no_tables(monkeypatch)
    code, _, _ = call(["evaluate", "--checkpoint", "expert", "--split", "val", "--seed", "7",
                       "--trials", "4"], capsys)
    assert code == 0
    cfg = calls[0]["cfg"]
    assert (cfg.split, cfg.seed) == ("val", 7) and list(cfg.seeds()) == [20007, 20008, 20009,
                                                                         20010]
    code, _, err = call(["evaluate", "--checkpoint", "expert", "--split", "test", "--seed",
                         "9999", "--trials", "2"], capsys)
    assert code == 2 and "split 'test' holds seeds 30000-39999" in err
    code, _, err = call(["evaluate", "--checkpoint", "expert", "--split", "train"], capsys)
    assert code == 2 and "train" in err


def test_report_split_flag(capsys, tmp_path):
    code, out, _ = call(["report", "--store", _fixture_store(tmp_path)], capsys)
    assert code == 0 and out.startswith("Split shown: test: seeds 30000-39999")
    code, _, err = call(["report", "--split", "val", "--store", _fixture_store(tmp_path)],
                        capsys)
    assert code == 2 and "has no 'val' rows (it holds: test)" in err


def test_report_seed_runs_prints_each_run_and_the_curve_over_demos(capsys, tmp_path):
    from tests.scaling.test_seeds import seed_run_folder

    comparisons = tmp_path / "comparisons"
    code, _, err = call(["report", "--seed-runs", str(comparisons)], capsys)
    assert code == 2 and "no seeds/<run>/seeds.csv there" in err
    seed_run_folder(comparisons, "few", 25)
    code, _, err = call(["report", "--seed-runs", str(comparisons)], capsys)
    assert code == 2 and "needs at least two seed runs" in err
    seed_run_folder(comparisons, "more", 50, 1.0)
    code, out, _ = call(["report", "--seed-runs", str(comparisons)], capsys)
    assert code == 0 and "- 25 demos (few): Measured on 25 demos" in out
    assert "| task | arm | 25 demos (1,500 steps) | 50 demos (3,000 steps) |" in out
    assert "| push_pumpkin_left | TAP (Stage 2) | 30.0 [12.5, 50.0] (20, 40) | 100.0 [100.0, " \
        "100.0] (100, 100) |" in out
    assert "push_pumpkin_left, 50 demos (2+ seeds)" in out and "TAP (Stage 2) is ahead" in out


def test_evaluate_sweep_becomes_overrides(monkeypatch, capsys, tmp_path):
    from tap_core.evaluation.grids import parse_sweep

    calls = capture(monkeypatch, [("tap_core.evaluation.runner", "evaluate"),
                                  ("tap_core.cli.evaluate", "evaluate")], result=pd.DataFrame)
    _no_tables(monkeypatch)
    code, _, _ = call(["evaluate", "--checkpoint", "expert", "--sweep",
                       "camera.azimuth=-30:30:10"], capsys)
    assert code == 0
    overrides = parse_sweep("camera.azimuth=-30:30:10")
    cfg = calls[0]["cfg"]
    assert cfg.overrides == overrides and cfg.scenarios == list(overrides)
    assert len(cfg.scenarios) == 7


def test_evaluate_missing_checkpoint_exit_2(capsys, tmp_path):
    code, _, err = call(["evaluate", "--checkpoint", str(tmp_path / "nope")], capsys)
    assert code == 2 and err.startswith("tap evaluate: error: model 'nope': no checkpoint")


def test_experiment_hands_over_experiment(monkeypatch, capsys, tmp_path):
    runs = capture(monkeypatch, [("tap_core.experiment", "run_experiment")], result={})
    exports = capture(monkeypatch, [("tap_core.experiment", "export_fixtures"),
                                    ("tap_core.cli.experiment", "export_fixtures")])
    argv = ["experiment", "--scale", "default", "--out", "o", "--workers", "1", "--seed", "2",
            "--export-fixtures", str(tmp_path / "fx")]
    assert call(argv, capsys)[0] == 0
    want = Experiment(scale="default", out="o", workers=1, seed=2)
    assert runs[0]["exp"] == want
    assert exports[0]["exp"] == want and exports[0]["dest"] == tmp_path / "fx"
    assert call(["experiment", "--export-only", "--export-fixtures", "fx"], capsys)[0] == 0
    assert len(runs) == 1 and exports[1]["exp"] == Experiment()
    code, _, err = call(["experiment", "--scale", "huge"], capsys)
    assert code == 2 and "huge" in err


def _fixture_store(tmp_path: Path) -> str:
    """A copy of the fixture results store (opening a store may write to it)."""
    import shutil

    shutil.copy(REPO / "fixtures" / "results.db", tmp_path / "results.db")
    return f"sqlite:///{tmp_path / 'results.db'}"


def test_report_prints_the_three_tables(capsys, tmp_path):
    code, out, _ = call(["report", "--store", _fixture_store(tmp_path)], capsys)
    assert code == 0
    assert "### Real-world protocol" in out and "### SIMPLER layout" in out
    assert "### Automatic failure suggestions (counts)" in out
    assert "By subtype" in out and "repetitive_looping" in out


def _fake_bench(monkeypatch) -> list:
    seen: list = []
    module = types.ModuleType("_tap_fake_bench")

    def bench(opts):
        seen.append(opts)
        return {"fake.metric": 1.5}

    module.bench = bench
    monkeypatch.setitem(sys.modules, "_tap_fake_bench", module)
    import tap_core.cli.bench as cli_bench

    monkeypatch.setattr(cli_bench, "BENCHES", ["_tap_fake_bench:bench", "_tap_missing:bench"])
    return seen


def test_bench_options_and_json(monkeypatch, capsys, tmp_path):
    seen = _fake_bench(monkeypatch)
    out = tmp_path / "b.json"
    argv = ["bench", "--only", "fake", "--quick", "--workers", "3", "--json", str(out)]
    code, text, _ = call(argv, capsys)
    assert code == 0 and "fake.metric" in text
    opts = seen[0]
    assert (opts.quick, opts.workers, list(opts.only)) == (True, 3, ["fake"])
    payload = json.loads(out.read_text())
    assert payload["fake.metric"] == 1.5 and "torch" in payload["_meta"]


def test_a_bench_that_fails_is_reported_missing_and_the_rest_still_run(monkeypatch, capsys,
                                                                       tmp_path):
    seen = _fake_bench(monkeypatch)
    out = tmp_path / "b.json"
    code, text, _ = call(["bench", "--quick", "--json", str(out)], capsys)
    assert code == 1 and len(seen) == 1  # the fake ran although the other could not
    assert "fake.metric" in text and "_tap_missing:bench  missing: ModuleNotFoundError" in text
    payload = json.loads(out.read_text())
    assert payload["fake.metric"] == 1.5
    assert "ModuleNotFoundError" in payload["_missing"]["_tap_missing:bench"]


def _play_summary() -> dict:
    return {"episodes_written": 2, "episodes_skipped_existing": 0, "episodes_total": 2,
            "robot_seconds_simulated": 0, "wall_seconds": 0.1, "contact_share": 0.0,
            "grasp_share": 0.0, "objects_moved_per_episode": 0.0}


def test_collect_play_hands_over_play_config(monkeypatch, capsys, tmp_path):
    calls = capture(monkeypatch, [("tap_core.data.collect", "collect_play"),
                                  ("tap_core.cli.collect", "collect_play")],
                    result=_play_summary)
    argv = ["collect", "play", "--hours", "0.5", "--out", str(tmp_path), "--workers", "2",
            "--seed", "4", "--reset-every", "7"]
    code, out, _ = call(argv, capsys)
    assert code == 0 and "play: 2 episodes written" in out
    got = calls[0]
    assert (got["hours"], Path(got["out"]), got["workers"], got["seed"]) == (0.5, tmp_path, 2, 4)
    assert got["cfg"] == PlayConfig(reset_every=7)
    call(["collect", "play", "--hours", "1", "--out", "o"], capsys)
    assert (calls[1]["workers"], calls[1]["seed"]) == (1, 0)
    assert (calls[1].get("cfg") or PlayConfig()) == PlayConfig()


def _expert_summary() -> dict:
    return {"written": 3, "existing": 0, "failed": 1, "attempted": 4, "failed_earlier": 0,
            "kept": 3, "target": 3}


def test_collect_expert_hands_over_arguments(monkeypatch, capsys, tmp_path):
    calls = capture(monkeypatch, [("tap_core.data.collect", "collect_expert"),
                                  ("tap_core.cli.collect", "collect_expert")],
                    result=_expert_summary)
    argv = ["collect", "expert", "--task", "lift_block", "--episodes", "3", "--out",
            str(tmp_path), "--scenario", "viewpoint", "--seed", "9", "--noise", "0.3",
            "--source", "other_task", "--workers", "2", "--keep-failed", "--max-attempts", "5"]
    code, out, _ = call(argv, capsys)
    assert code == 0 and "3 episodes written" in out and "(kept)" in out
    got = calls[0]
    assert Path(got.pop("out")) == tmp_path
    assert got == {"task": "lift_block", "episodes": 3, "workers": 2, "scenario": "viewpoint",
                   "seed": 9, "noise": 0.3, "source": "other_task", "keep_failed": True,
                   "max_attempts": 5}
    call(["collect", "expert", "--task", "lift_block", "--episodes", "3", "--out", "o"], capsys)
    defaults = {k: v for k, v in calls[1].items() if k not in ("task", "episodes", "out")}
    assert {**{"scenario": "standard", "seed": 0, "noise": 0.0, "source": "expert",
               "keep_failed": False, "max_attempts": None}, **defaults} == {
        "workers": 1, "scenario": "standard", "seed": 0, "noise": 0.0, "source": "expert",
        "keep_failed": False, "max_attempts": None}
    code, _, err = call(["collect", "expert", "--task", "lift_block", "--episodes", "3",
                         "--out", "o", "--source", "nobody"], capsys)
    assert code == 2 and "nobody" in err


def test_figures_attention_hands_over_attention_config(monkeypatch, capsys, tmp_path):
    import tap_core.attention.figures as figs
    from tap_core.attention.gradcam import AttentionConfig

    loaded: list[str] = []
    monkeypatch.setattr("tap_core.checkpoint.load", lambda p: loaded.append(p) or p)
    monkeypatch.setattr(figs, "collect_episodes", lambda paths: [(str(p), p) for p in paths])
    rows = capture(monkeypatch, [("tap_core.attention.figures", "grid_rows"),
                                 ("tap_core.cli.figures", "grid_rows")], result=[1, 2])
    grids = capture(monkeypatch, [("tap_core.attention.figures", "attention_grid"),
                                  ("tap_core.cli.figures", "attention_grid")], result="FIG")
    patch(monkeypatch, ("tap_core.plotting", "tap_core.cli.figures"), "figure_bytes",
          lambda fig, fmt: b"%PDF")
    patch(monkeypatch, ("tap_core.cli.figures",), "collect_episodes", figs.collect_episodes)
    out = tmp_path / "f.pdf"
    argv = ["figures", "attention", "--stage1", "s1", "--stage2", "s2", "--bc", "bc",
            "--episodes", "e1", "e2", "e3", "--frames", "0", "2", "--max-episodes", "2",
            "--target", "dim:3", "--method", "gradcam", "--layer", "feature_layer",
            "--smoothgrad", "4", "--normalisation", "per_map", "--out", str(out)]
    code, text, _ = call(argv, capsys)
    assert code == 0 and out.read_bytes() == b"%PDF" and "2 rows x 4 columns" in text
    assert loaded == ["s1", "s2", "bc"]
    got = rows[0]
    assert list(got["models"]) == ["Stage 1", "Stage 2", "Standard BC"]
    assert got["episodes"] == [("e1", "e1"), ("e2", "e2")] and list(got["frames"]) == [0, 2]
    assert got["config"] == AttentionConfig(target="dim:3", layer="feature_layer",
                                            smoothgrad_samples=4)
    assert grids[0]["normalisation"] == "per_map"


def test_labels_export_import_stats_round_trip(capsys, tmp_path):
    url = f"sqlite:///{tmp_path / 'a.db'}"
    out = tmp_path / "labels.json"
    assert call(["labels", "export", "--store", url, "--out", str(out)], capsys)[0] == 0
    assert isinstance(json.loads(out.read_text()), dict | list)
    code, text, _ = call(["labels", "export", "--format", "csv", "--store", url], capsys)
    assert code == 0
    assert call(["labels", "import", str(out), "--store", url], capsys)[0] == 0
    code, text, _ = call(["labels", "stats", "--store", url, "--json"], capsys)
    assert code == 0 and json.loads(text)["counts"]["episodes"] == 0
    code, _, err = call(["labels", "import", str(tmp_path / "nope.json"), "--store", url],
                        capsys)
    assert code == 2 and err.startswith("tap labels: error:")
    assert call(["labels", "export", "--format", "xml"], capsys)[0] == 2


def test_sweep_hands_over_sweep_config(monkeypatch, capsys, tmp_path):
    play, expert = tmp_path / "p", tmp_path / "e"
    play.mkdir()
    expert.mkdir()
    patch(monkeypatch, ("tap_core.scaling.budget_sweep", "tap_core.cli.sweep"), "check_protocol",
          lambda cfg: None)
    patch(monkeypatch, ("tap_core.scaling.table", "tap_core.cli.sweep"), "summarize",
          lambda table: None)
    patch(monkeypatch, ("tap_core.scaling.table", "tap_core.cli.sweep"), "describe",
          lambda summary: ["**ok**"])
    calls = capture(monkeypatch, [("tap_core.scaling.budget_sweep", "run_sweep"),
                                  ("tap_core.cli.sweep", "run_sweep")], result=pd.DataFrame)
    argv = ["sweep", "--stage1-steps", "500", "1k", "--stage2-steps", "2k", "--data-play",
            str(play), "--data-expert", str(expert), "--out", str(tmp_path / "o"),
            "--trials", "2", "--tasks", "put_carrot_on_plate", "--scenario", "viewpoint",
            "--workers", "3", "--seed", "1", "--csv", str(tmp_path / "g.csv"), "--keep-videos",
            "failures", "--set", "lr=3e-4", "--set", "augment=true", "--set", "batch_size=8"]
    code, out, _ = call(argv, capsys)
    assert code == 0 and "ok" in out
    assert calls[0]["cfg"] == SweepConfig(
        stage1_steps=[500, 1000], stage2_steps=[2000], data_play=[play], data_expert=[expert],
        out=tmp_path / "o", trials=2, tasks=["put_carrot_on_plate"], scenario="viewpoint",
        workers=3, seed=1, csv=tmp_path / "g.csv", keep_videos="failures",
        train_options={"lr": 3e-4, "augment": True, "batch_size": 8})
    code, _, err = call(["sweep", "--stage1-steps", "x", "--stage2-steps", "1", "--data-play",
                         "p", "--data-expert", "e", "--out", "o"], capsys)
    assert code == 2 and "x" in err
    code, _, err = call([*argv[:7], str(tmp_path / "none"), *argv[8:]], capsys)
    assert code == 2 and "does not exist" in err


def test_expert_eval_parses(monkeypatch, capsys):
    from tap_core.cli import expert_eval
    from tap_core.sim.expert_eval import ExpertResult

    fields = inspect.signature(ExpertResult).parameters
    result = ExpertResult(**{k: (k if k == "task" else 0.0) for k in fields})
    calls = capture(monkeypatch, [("tap_core.sim.expert_eval", "evaluate_expert"),
                                  ("tap_core.cli.expert_eval", "evaluate_expert")],
                    result=result)
    assert expert_eval.main(["--episodes", "2", "--tasks", "lift_block", "--noise", "0.1",
                             "--scenario", "viewpoint"]) == 0
    assert calls[0] == {"task": "lift_block", "episodes": 2, "scenario": "viewpoint",
                        "noise": 0.1}
    with pytest.raises(SystemExit) as stop:
        expert_eval.main(["--help"])
    assert stop.value.code == 0
    assert "--episodes" in capsys.readouterr().out


def test_python_m_tap_core_cli_help():
    env = {**os.environ, "COLUMNS": "200"}
    done = subprocess.run([sys.executable, "-m", "tap_core.cli", "--help"], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "evaluate" in done.stdout and "sweep" in done.stdout


def test_bench_lerobot_and_adapter_quick(capsys, tmp_path):
    """The two new benches run through `tap bench --only lerobot adapter --quick --json`."""
    out = tmp_path / "x.json"
    code, text, err = call(["bench", "--only", "lerobot", "adapter", "--quick", "--json",
                            str(out)], capsys)
    assert code == 0, err
    payload = json.loads(out.read_text())
    assert payload["lerobot.import_frames_per_s"] > 0
    assert payload["adapter.qwen_tiny_ms_per_action"] > 0
    assert payload["adapter.qwen_tiny_gradcam_ms"] > 0
    assert "tap_core.bench.sim" not in text  # --only selected just the two


def test_bench_workspace_times_seeding_beside_a_plain_copy(capsys, tmp_path):
    out = tmp_path / "w.json"
    code, _, err = call(["bench", "--only", "workspace", "--quick", "--json", str(out)], capsys)
    assert code == 0, err
    payload = json.loads(out.read_text())
    assert payload["workspace.seed_s"] > 0 and payload["workspace.copytree_s"] > 0
    assert payload["workspace.seed_ratio"] == pytest.approx(
        payload["workspace.seed_s"] / payload["workspace.copytree_s"])
    assert 0 < payload["workspace.resync_s"]


def test_bench_functions_take_bench_options():
    from tap_core.bench import BenchOptions
    from tap_core.cli.bench import BENCHES, selected

    assert selected(["lerobot", "adapter"]) == ["tap_core.bench.lerobot:bench",
                                                "tap_core.bench.adapters:bench"]
    for entry in BENCHES:
        module, func = entry.split(":")
        import importlib

        hints = inspect.signature(getattr(importlib.import_module(module), func)).parameters
        assert [p.annotation for p in hints.values()] in (["BenchOptions"], [BenchOptions])


def test_report_markdown_adds_the_fixtures_checkpoints_and_size_only_for_their_store(
        capsys, tmp_path):
    code, out, _ = call(["report", "--markdown"], capsys)  # the default store: the fixtures'
    assert code == 0 and "- `stage2` trained on" in out and "- `fixtures/` holds" in out
    code, other, _ = call(["report", "--markdown", "--store", _fixture_store(tmp_path)], capsys)
    assert code == 0 and "SIMPLER Avg-All: tap_stage2" in other  # another run's store
    assert "`stage2` trained on" not in other and "`fixtures/` holds" not in other


def test_tap_help_is_fast():
    """`tap --help` imports no subcommand (no torch)."""
    done = subprocess.run([sys.executable, "-X", "importtime", "-m", "tap_core.cli", "--help"],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0
    assert " torch\n" not in done.stderr and "tap_core.train" not in done.stderr


def test_the_documented_train_commands_train_the_default_experiments_recipe():
    """docs/cli.md's three `tap train` lines give the TrainConfigs `tap experiment --scale
    default` trains, but for where the data and runs are."""
    import shlex

    from tap_core.cli._tyro import parse

    text = (REPO / "docs" / "cli.md").read_text().replace("\\\n", " ")
    lines = [shlex.split(line)[2:] for line in text.splitlines() if line.startswith("tap train")]
    documented = [parse(TrainConfig, argv, "tap train") for argv in lines]
    trains = Experiment(scale="default").trains()
    assert len(documented) == 3
    for doc, run in zip(documented, (trains["stage1"], trains["stage2"], trains["bc"]),
                        strict=True):
        skip = {"data", "out", "init_from"}
        assert {k: v for k, v in vars(doc).items() if k not in skip} == \
               {k: v for k, v in vars(run).items() if k not in skip}
        assert (doc.init_from is None) == (run.init_from is None)
