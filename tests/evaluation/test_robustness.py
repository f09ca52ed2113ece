"""Perturbation testing core: sweep specs, live scenes, paired runs, resumable sweeps, curves."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from tap_core import checkpoint
from tap_core.errors import ConfigError, SimError
from tap_core.evaluation.grids import parse_sweep, perturbation_fields, sweep_point
from tap_core.evaluation.live import (
    LiveScene,
    actions_figure,
    model_names,
    policy_choices,
    run_policies,
    run_recording,
    side_by_side,
)
from tap_core.evaluation.protocol import EXPERT, EvalConfig
from tap_core.evaluation.runner import RayExecutor, SweepTask, evaluate_with_ray, run_sweep
from tap_core.evaluation.tables.curves import curve_figure, read_curve, robustness_curve
from tap_core.evaluation.tables.success import scenario_table, wilson
from tap_core.model import TapConfig, TapPolicy
from tap_core.sim import CATEGORIES, Perturbation, make_env
from tap_core.sim.perturb import BASE_AZIMUTH, BASE_DISTANCE, BASE_ELEVATION, CAMERA_LOOK_AT
from tap_core.store import LabelStore
from tap_core.video import mp4_bytes
from tests.conftest import require_or_skip

PUMPKIN = "push_pumpkin_left"  # the shortest task (40 steps)
TINY = dict(image_size=128, encoder_channels=(8, 8), feature_channels=8, token_grid=4,
            d_model=32, n_layers=1, n_heads=2, head_hidden=32)


def tiny_checkpoint(path, seed: int = 0):
    """An untrained behaviour-cloning checkpoint that runs in the 128x128 sim."""
    import torch

    torch.manual_seed(seed)
    policy = TapPolicy(TapConfig(**TINY))
    policy.stage = "behavior_cloning"
    return checkpoint.save(policy, path)


# ----------------------------------------------------------------------------- sweep specs
def test_parse_sweep_grid_names_and_fields() -> None:
    grid = parse_sweep("camera.azimuth=-30:30:10")
    assert list(grid) == [f"camera.azimuth={v}" for v in (-30, -20, -10, 0, 10, 20, 30)]
    assert grid["camera.azimuth=-30"] == {"camera_azimuth": -30.0}
    assert grid["camera.azimuth=0"] == {}  # the standard scene
    assert [sweep_point(s) for s in list(grid)[:2]] == [("camera.azimuth", -30.0),
                                                          ("camera.azimuth", -20.0)]
    assert sweep_point("viewpoint") is None
    assert list(parse_sweep("distractors.count=1,3").values()) == [
        {"distractor_count": 1}, {"distractor_count": 3}]
    levels = parse_sweep("camera.level=1:5")
    assert len(levels) == 5 and levels["camera.level=5"]["camera_azimuth"] == 15.0
    assert list(parse_sweep("camera.distance=1:1.2:0.1").values())[-1] == {
        "camera_distance": 1.2}


@pytest.mark.parametrize("spec, match", [
    ("camera.azimuth", "DIM=START:STOP:STEP"),
    ("zoom=1:2", "unknown sweep dimension 'zoom'"),
    ("camera.azimuth=0:10:0", "step must not be 0"),
    ("camera.azimuth=a:b", "START:STOP:STEP"),
    ("camera.azimuth=10:0:5", "never goes"),
    ("camera.azimuth=-200:0:100", r"camera_azimuth=-200.0 must be a finite number in \[-90, 90\]"),
    ("camera.elevation=-60:0:30", "inside or below the table"),
    ("camera.azimuth=0:80:1", "more than 41 points"),
    ("distractors.count=0.5", "whole numbers"),
    ("distractors.count=9", "distractor_count=9"),
    ("camera.azimuth=5,5", "repeats"),
])
def test_bad_sweep_specs_say_what_is_wrong(spec, match) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_sweep(spec)


def test_sweep_points_build_the_scene_they_name() -> None:
    """camera.azimuth turns the camera about the look-at point's vertical axis (same height and
    distance); distractors.count adds that many distractors that show up in the image."""
    grid = parse_sweep("camera.azimuth=0,30")
    poses = []
    for fields in grid.values():
        env = make_env(PUMPKIN, Perturbation(**fields), seed=2, image_size=64)
        poses.append(env.model.cam_pos[env.model.camera("third_person").id] - CAMERA_LOOK_AT)
    a, b = poses
    assert np.linalg.norm(a) == pytest.approx(BASE_DISTANCE) == pytest.approx(np.linalg.norm(b))
    assert a[2] == pytest.approx(b[2])  # same height: elevation unchanged
    assert np.degrees(np.arcsin(a[2] / np.linalg.norm(a))) == pytest.approx(BASE_ELEVATION)
    turned = np.degrees(np.arctan2(b[1], b[0]) - np.arctan2(a[1], a[0]))
    assert np.degrees(np.arctan2(a[1], a[0])) == pytest.approx(BASE_AZIMUTH)
    assert turned == pytest.approx(30.0)
    fields = parse_sweep("distractors.count=3")["distractors.count=3"]
    env = make_env(PUMPKIN, Perturbation(**fields), seed=2, image_size=64)
    obs = env.reset()
    assert sum(r == "distractor" for r in env.roles.values()) == 3
    assert (obs.seg == CATEGORIES.index("distractor")).sum() > 10


# ----------------------------------------------------------------------------- live scene
def test_live_scene_matches_a_freshly_built_env() -> None:
    """Re-applying perturbations in place (in any order) gives exactly what make_env gives:
    lights and camera do not compound, home offset / noise / instruction follow the seed."""
    seed = 5
    scene = LiveScene(PUMPKIN, Perturbation(), seed, image_size=64)
    sequence = [Perturbation(light_intensity=0.5, light_color=(1.0, 0.7, 0.7)),
                Perturbation(light_intensity=0.5, light_color=(1.0, 0.7, 0.7)),
                Perturbation(camera_azimuth=20.0, camera_roll=4.0, home_offset=0.3),
                Perturbation(noise_std=6.0, instruction=1), Perturbation()]
    for p in sequence:
        got = scene.show(p, seed)
        want = make_env(PUMPKIN, p, seed=seed, image_size=64).reset()
        np.testing.assert_array_equal(got.rgb, want.rgb)
        np.testing.assert_array_equal(got.state, want.state)
        assert scene.env.instruction == p.instruction_for(scene.env.task)
    assert scene.preview(96, 80).shape == (80, 96, 3)
    with pytest.raises(SimError, match="tablecloth or distractors"):
        scene.show(Perturbation(tablecloth="red_checker"), seed)
    with pytest.raises(SimError, match="tablecloth or distractors"):
        scene.show(Perturbation(distractor_count=2), seed)
    assert scene.perturbation == sequence[-1]  # a refused perturbation changes nothing
    cloth = Perturbation(tablecloth="blue_gingham")
    info = LiveScene(PUMPKIN, cloth, seed, image_size=64).describe()
    assert info["tablecloth"] == "blue_gingham" and info["objects"]["target"] == ["pumpkin"]


# ----------------------------------------------------------------------------- paired runs
def test_two_policies_start_from_the_same_state_and_are_stored(tmp_path) -> None:
    ckpt = tiny_checkpoint(tmp_path / "ckpt" / "tiny")
    url = f"sqlite:///{tmp_path}/results.db"
    pert = Perturbation(camera_azimuth=8.0, distractor_count=2, home_offset=0.2)
    runs = run_policies(PUMPKIN, 7, pert, {"tiny": str(ckpt), "expert": EXPERT},
                           store_url=url)
    a, b = (r.rollout for r in runs)
    np.testing.assert_array_equal(a.frames[0], b.frames[0])
    np.testing.assert_array_equal(a.trace.ee_pos[0], b.trace.ee_pos[0])
    for name in a.trace.object_pos:
        np.testing.assert_array_equal(a.trace.object_pos[name][0], b.trace.object_pos[name][0])
    assert runs[0].maps is not None and runs[0].maps.shape == (len(a.actions), 128, 128)
    assert runs[1].maps is None  # the expert has no network
    store = LabelStore(url)
    assert {e["model"] for e in store.episodes()} == {"tiny", "expert"}
    failed = store.episodes(failures_only=True)
    assert [e["model"] for e in failed] == [m for m, r in zip(("tiny", "expert"), (a, b),
                                                              strict=True) if not r.success]
    assert failed and failed[0]["suggestion"] is not None  # in the labelling queue
    for ep in store.episodes():
        assert (tmp_path / ep["video"]).is_file() and (tmp_path / ep["trace"]).is_file()
        assert ep["extras"]["perturbation"] == perturbation_fields(pert)
    again = run_policies(PUMPKIN, 7, pert, {"tiny": str(ckpt)}, store_url=url,
                            attention_maps=False)
    assert again[0].episode_id == runs[0].episode_id and len(store.episodes()) == 2
    np.testing.assert_array_equal(again[0].rollout.actions, a.actions)  # deterministic
    store.close()
    assert run_recording(runs).startswith(b"RRF2")
    both = side_by_side([a.frames, b.frames[:5]])
    assert both.shape == (len(a.frames), 128, 256, 3)
    assert b"ftyp" in mp4_bytes(both)[:32]
    fig = actions_figure(runs)
    assert len(fig.axes) == 8 and len(fig.axes[0].lines) == 2


def test_checkpoint_of_another_image_size_is_refused(tmp_path) -> None:
    policy = TapPolicy(TapConfig(**{**TINY, "image_size": 64}))
    policy.stage = "behavior_cloning"
    ckpt = checkpoint.save(policy, tmp_path / "small")
    with pytest.raises(ConfigError, match="reads 64x64 frames"):
        run_policies(PUMPKIN, 0, Perturbation(), {"small": str(ckpt)},
                        store_url=f"sqlite:///{tmp_path}/r.db")


def test_policy_choices_fall_back_to_the_expert(tmp_path) -> None:
    choices, picks, note = policy_choices(tmp_path)
    assert picks == ["scripted expert (reference)"] * 2 and "scripted expert" in note
    tiny_checkpoint(tmp_path / "checkpoints" / "stage2")
    tiny_checkpoint(tmp_path / "checkpoints" / "bc")
    choices, picks, note = policy_choices(tmp_path)
    assert picks == ["checkpoints/stage2.safetensors", "checkpoints/bc.safetensors"]
    assert note is None and choices["scripted expert (reference)"] == EXPERT
    assert model_names([*picks, picks[0], "scripted expert (reference)"]) == [
        "stage2", "bc", "stage2-2", "expert"]


# ----------------------------------------------------------------------------- sweeps
def _sweep_cfg(tmp_path, trials: int = 1, spec: str = "camera.azimuth=-10,10") -> EvalConfig:
    grid = parse_sweep(spec)
    return EvalConfig(models={"expert": EXPERT}, tasks=[PUMPKIN], scenarios=list(grid),
                      overrides=grid, trials=trials, workers=1,
                      store_url=f"sqlite:///{tmp_path}/sweep.db", keep_videos="none")


def test_cancelled_sweep_resumes_without_rerunning_finished_trials(tmp_path) -> None:
    cfg = _sweep_cfg(tmp_path)
    seen = []
    first = run_sweep(cfg, progress=False, on_progress=lambda d, t: seen.append((d, t)),
                         should_stop=lambda: len(seen) >= 1)
    assert len(first) == 1 and seen == [(1, 2)]
    done_uid = first["uid"][0]
    later = []
    rows = run_sweep(cfg, progress=False, on_progress=lambda d, t: later.append((d, t)))
    assert later == [(2, 2)]  # only the missing trial ran
    assert len(rows) == 2 and set(rows["scenario"]) == set(cfg.scenarios)
    assert int(rows.loc[rows.uid == done_uid, "id"].iloc[0]) == int(first["id"][0])
    more = run_sweep(_sweep_cfg(tmp_path, trials=2), progress=False)
    assert len(more) == 4 and set(rows["uid"]) <= set(more["uid"])
    curve = robustness_curve(more)
    assert list(curve["strength"]) == [-10.0, 10.0] and set(curve["trials"]) == {2}


def test_sweep_task_runs_in_the_background_and_cancels(tmp_path) -> None:
    task = SweepTask(_sweep_cfg(tmp_path, trials=1, spec="camera.azimuth=-10:10:5"))
    assert task.total == 5
    task.start()
    task.cancel()
    assert task.wait(60) and task.error is None and task.cancelled
    assert task.done < 5
    resumed = SweepTask(task.cfg).start()
    assert resumed.wait(60) and resumed.done == 5 and len(resumed.result) == 5
    finished = SweepTask(task.cfg).start()  # nothing left to run: shows 5/5 at once
    assert finished.wait(30) and finished.done == finished.total == 5


def test_curve_and_scenario_table_numbers() -> None:
    rows = []
    for model, wins in (("tap", (3, 1)), ("bc", (1, 0))):
        for point, k in zip(("camera.azimuth=-10", "camera.azimuth=10"), wins, strict=True):
            rows += [{"task": PUMPKIN, "model": model, "scenario": point, "success": i < k,
                      "partial": True} for i in range(4)]
    df = pd.DataFrame(rows)
    curve = robustness_curve(df)
    tap = curve[curve.model == "tap"].set_index("strength")
    assert tap.loc[-10.0, "rate"] == 75.0 and tap.loc[10.0, "rate"] == 25.0
    assert (tap.loc[-10.0, "ci_low"], tap.loc[-10.0, "ci_high"]) == pytest.approx(wilson(3, 4))
    fig = curve_figure(curve)
    assert len(fig.axes[0].lines) == 2 and len(fig.axes[0].collections) == 2  # lines + bands
    table = scenario_table(df.assign(scenario=df.scenario.map(
        {"camera.azimuth=-10": "viewpoint", "camera.azimuth=10": "standard"})))
    assert list(table["scenario"]) == ["standard", "viewpoint", "average"]
    assert table.loc[0, "tap"].startswith("25 [") and table.loc[2, "tap"] == "50"
    assert robustness_curve(df.assign(scenario="standard")).empty
    with pytest.raises(ConfigError, match="no sweep results"):
        curve_figure(robustness_curve(df.iloc[:0]))


def test_cli_evaluate_sweep(tmp_path) -> None:
    url = f"sqlite:///{tmp_path}/cli.db"
    cmd = [sys.executable, "-m", "tap_core.cli", "evaluate", "--checkpoint", "expert",
           "--tasks", PUMPKIN, "--sweep", "camera.azimuth=-10:10:20", "--trials", "1",
           "--workers", "1", "--store", url, "--keep-videos", "none"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "camera.azimuth=-10" in out.stdout and "camera.azimuth=10" in out.stdout
    bad = subprocess.run(cmd[:-6] + ["--sweep", "camera.azimuth=0:10:0", "--store", url],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "step must not be 0" in bad.stdout + bad.stderr
    assert "Traceback" not in bad.stderr


def test_ray_executor_matches_local(tmp_path) -> None:
    """A real local Ray cluster (2 CPUs, no dashboard) runs the trials the local executor
    runs; TAP_REQUIRE=ray makes a missing Ray a failure instead of a skip."""
    if importlib.util.find_spec("ray") is None:
        require_or_skip("ray", "ray is not installed (optional extra [ray]); the Ray executor "
                               "is untested here")
    import ray

    cfg = _sweep_cfg(tmp_path / "ray", trials=1)
    (tmp_path / "ray").mkdir()
    ray.init(address="local", num_cpus=2,  # a new instance, never a running cluster
             include_dashboard=False, log_to_driver=False)
    try:
        assert ray.is_initialized() and ray.cluster_resources()["CPU"] == 2
        rows = evaluate_with_ray(cfg, "local", progress=False)  # joins the cluster above
        again = evaluate_with_ray(cfg, "local", progress=False)  # resumes: nothing new
    finally:
        ray.shutdown()
    local = run_sweep(_sweep_cfg(tmp_path), progress=False)
    key = ["scenario", "seed"]
    assert len(rows) == 2
    pd.testing.assert_series_equal(rows.sort_values(key)["success"].reset_index(drop=True),
                                   local.sort_values(key)["success"].reset_index(drop=True))
    assert list(again["id"].sort_values()) == list(rows["id"].sort_values())


class _InProcessRay:
    """Just the part of Ray's API that RayExecutor uses, running each task in this process."""

    def __init__(self) -> None:
        self.cancelled: list = []

    def init(self, **_kwargs) -> None:
        pass

    def remote(self, num_cpus: float):
        return lambda fn: type("Remote", (), {"remote": staticmethod(lambda *a: (fn, a))})

    def wait(self, pending, num_returns: int, timeout: float):
        return pending[:num_returns], pending[num_returns:]

    def get(self, ref):
        fn, args = ref
        return fn(*args)

    def cancel(self, ref) -> None:
        self.cancelled.append(ref)


def test_ray_executor_stores_resumes_and_cancels_through_evaluate(monkeypatch, tmp_path) -> None:
    fake = _InProcessRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    cfg = _sweep_cfg(tmp_path / "ray", trials=1)
    (tmp_path / "ray").mkdir()
    seen = []
    first = RayExecutor("local").evaluate(cfg, progress=False,
                                             on_progress=lambda d, t: seen.append((d, t)),
                                             should_stop=lambda: len(seen) >= 1)
    assert len(first) == 1 and seen == [(1, 2)] and len(fake.cancelled) == 1
    rows = evaluate_with_ray(cfg, "local", progress=False)  # the missing trial only
    assert len(rows) == 2 and rows["success"].all()  # the scripted expert
    local = run_sweep(_sweep_cfg(tmp_path), progress=False)
    assert sorted(rows["uid"]) == sorted(local["uid"])  # identical trials, either executor


def test_a_saved_curve_reads_back_and_bad_ones_are_refused(tmp_path):
    from tap_core.errors import AnalysisError

    rows = pd.DataFrame([{"scenario": f"camera.azimuth={a}", "task": "t", "model": "m",
                          "success": i < 2, "split": "test"} for a in (-5, 5) for i in range(4)])
    curve = robustness_curve(rows)
    curve.to_csv(tmp_path / "c.csv", index=False)
    back = read_curve(tmp_path / "c.csv")
    assert back.equals(curve) and list(back["rate"]) == [50.0, 50.0]
    curve.assign(rate=150.0).to_csv(tmp_path / "c.csv", index=False)
    with pytest.raises(AnalysisError, match=r"percentages in \[0, 100\]"):
        read_curve(tmp_path / "c.csv")
    curve.assign(trials="many").to_csv(tmp_path / "c.csv", index=False)
    with pytest.raises(AnalysisError, match="must be numbers"):
        read_curve(tmp_path / "c.csv")
    with pytest.raises(AnalysisError, match="cannot read the CSV"):
        read_curve(tmp_path / "none.csv")
    curve.assign(ci_low=90.0, ci_high=10.0).to_csv(tmp_path / "c.csv", index=False)
    with pytest.raises(AnalysisError, match=r"row 2: ci_low <= rate <= ci_high"):
        read_curve(tmp_path / "c.csv")
    curve.assign(successes=9).to_csv(tmp_path / "c.csv", index=False)
    with pytest.raises(AnalysisError, match=r"row 2: successes must lie in \[0, trials\]"):
        read_curve(tmp_path / "c.csv")


@pytest.mark.parametrize("spec", ["camera.azimuth=-1e308:1e308:1e-308",
                                  "camera.azimuth=0:1e308:1", "camera.azimuth=0:10:1e-300"])
def test_a_grid_of_astronomical_size_is_refused_by_name(spec):
    from tap_core.errors import ConfigError

    with pytest.raises(ConfigError, match="more than .* points"):
        parse_sweep(spec)


def test_the_scenario_table_sorts_sweep_points_by_their_number():
    points = [-10, -30, 20, -20, 0, 10, 30]
    df = pd.DataFrame([{"task": "push_pumpkin_left", "scenario": f"camera.azimuth={p}",
                        "model": m, "success": (p + i) % 2 == 0, "split": None}
                       for p in points for m in ("a", "b") for i in range(3)])
    df = pd.concat([df, df.iloc[:2].assign(scenario="standard")])
    rows = scenario_table(df)["scenario"].tolist()
    assert rows == ["standard", *(f"camera.azimuth={p}" for p in sorted(points)), "average"]


def test_a_grid_on_the_scene_shown_keeps_the_scene_and_sweeps_its_dimension():
    """The Perturbation page's grid runs on the scene it shows: the swept field is the
    point's (0 included), every other field the scene's."""
    from tap_core.errors import ConfigError
    from tap_core.evaluation.grids import on_scene
    from tap_core.sim.perturb import Perturbation

    scene = perturbation_fields(Perturbation(distractors=("red_cube", "black_mug"),
                                             light_intensity=0.6, camera_azimuth=15.0))
    grid = on_scene(parse_sweep("camera.azimuth=-10:10:10"), scene)
    assert [g.get("camera_azimuth", 0.0) for g in grid.values()] == [-10.0, 0.0, 10.0]  # 0 too
    assert all(list(g["distractors"]) == ["red_cube", "black_mug"] for g in grid.values())
    assert all(g["light_intensity"] == 0.6 for g in grid.values())
    with pytest.raises(ConfigError, match="on the scene shown"):
        on_scene(parse_sweep("distractors.count=1,2"), scene)  # by name and by count
