"""The committed fixtures load with the current code and agree with themselves."""

import json

import numpy as np
import pytest
import torch

from tap_core import checkpoint
from tap_core.data.episode import list_episodes, read_episode
from tap_core.data.trace import load_trace
from tap_core.store import read_results
from tap_core.video import read_mp4
from tap_core.workspace import FIXTURES

CKPTS = sorted((FIXTURES / "checkpoints").glob("*.safetensors"))
pytestmark = pytest.mark.skipif(not CKPTS, reason="fixtures/checkpoints not produced yet")


@pytest.mark.parametrize("path", CKPTS, ids=lambda p: p.stem)
def test_every_fixture_checkpoint_loads_and_acts(path):
    policy = checkpoint.load(path)
    meta = checkpoint.read_sidecar(path)
    assert meta["provenance"]["command"] and meta["provenance"]["data"]["episodes"] > 0
    obs = torch.rand(1, 3, 128, 128)
    with torch.no_grad():
        if policy.stage == "inverse_dynamics":
            action = policy.predict(obs, next_obs=obs)
        else:
            action = policy.predict(obs, instruction=["put the carrot on the plate"])
    assert action.shape == (1, 7) and torch.isfinite(action).all()


def test_stage2_starts_from_stage1_and_bc_from_scratch():
    s2 = checkpoint.read_sidecar(FIXTURES / "checkpoints" / "stage2.safetensors")
    bc = checkpoint.read_sidecar(FIXTURES / "checkpoints" / "bc.safetensors")
    assert s2["provenance"]["train_config"]["init_from"]
    assert bc["provenance"]["train_config"]["init_from"] is None
    assert s2["provenance"]["data"]["transitions"] == bc["provenance"]["data"]["transitions"]
    assert s2["provenance"]["step"] == bc["provenance"]["step"]


def test_evaluation_rows_agree_with_their_videos_and_traces():
    df = read_results(f"sqlite:///{FIXTURES / 'results.db'}")
    assert {"tap_stage2", "standard_bc", "expert"} <= set(df["model"])
    failures = df[~df["success"].astype(bool)]
    assert len(failures) and failures["video"].notna().all()  # every failure has its video
    for _, row in df.sample(min(len(df), 40), random_state=0).iterrows():
        trace = load_trace(FIXTURES / row["trace"])
        assert trace.num_steps == row["steps"]
        final = {k: np.asarray(v) for k, v in row["extras.final_poses"].items()}
        for name, pos in final.items():
            assert np.allclose(trace.object_pos[name][-1], pos, atol=1e-3)
        if isinstance(row["video"], str):
            frames = read_mp4(FIXTURES / row["video"])
            assert len(frames) == row["steps"] + 1


def test_fixture_episodes_of_each_source():
    eps = [read_episode(p) for p in list_episodes(FIXTURES / "datasets" / "samples")]
    assert {e.source for e in eps} == {"play", "other_task", "expert"}
    for e in eps:
        assert e.seg is not None and e.frames.shape[1:] == (128, 128, 3)
        assert (e.source == "expert") == bool(e.instruction)


def test_fixtures_stay_small():
    total = sum(p.stat().st_size for p in FIXTURES.rglob("*") if p.is_file())
    assert total < 40e6, f"fixtures/ is {total / 1e6:.1f} MB"
    report = json.loads((FIXTURES / "experiment.json").read_text())
    assert report["scale"] == "default" and report["timings_s"]["total"] > 0


def test_the_fixtures_carry_comparisons_over_three_training_seeds_per_arm():
    """comparisons/seeds/<run>/ of each --train-seeds run (seeds.csv, paired.csv, with the run
    in seeds.json): every trained arm over 3 or more seeds, each seed's value beside the mean,
    every pair of arms paired per seed and pooled; the runs at 25 and 50 demos per task with the
    5,000-step Stage 1 (at 25 over six seeds, two exports pooled; and with a Stage 1 per seed),
    and at 25 with the Stage 1 trained until validation R² 0.8, without and with the shared
    table.s demos (--grounding, its grounding.csv beside); and at 200 demos, every arm."""
    import pandas as pd

    from tap_core.evaluation.tables import ARM_PAIRS, BC, EXPERT, PHI_ONLY, TAP
    from tap_core.scaling import demo_curve, grounding, pooling, seed_files

    folders = seed_files.find_runs(FIXTURES / "comparisons")
    runs = {f.name: f for f in folders}
    found = {name: seed_files.read_run(f / seed_files.RUN_FILE) for name, f in runs.items()}
    assert {name: (r["real_world_demos"], r["stage1_until_r2"], r["grounding"],
                   r["shared_stage1"]) for name, r in found.items()} == {
        "default_seeds": (200, None, False, True), "grounding_r2": (25, 0.8, True, True),
        "scarce": (25, None, False, True), "scarce50": (50, None, False, True),
        "scarce_r2": (25, 0.8, False, True), "scarce_s1": (25, None, False, False)}
    assert found["scarce_s1"]["train_seeds"] == [3, 4, 5]
    assert len(found["scarce_s1"]["stage1_sha256"]) == 3
    assert found["grounding_r2"]["stage1_trained_steps"] == [27000]
    assert found["scarce_r2"]["stage1_trained_steps"] == [27000]
    # the 200-demo point: every arm over seeds 0-2, one 5,000-step Stage 1
    assert found["default_seeds"]["train_seeds"] == [0, 1, 2]
    assert found["default_seeds"]["arms"] == [TAP, BC, PHI_ONLY]
    assert found["default_seeds"]["stage1_trained_steps"] == [5000]
    # every test episode, agreeing with the tables: each model on the same episodes
    for name, models in (("scarce_s1", 10), ("default_seeds", 10)):
        episodes = pooling.read_episodes(runs[name] / seed_files.EPISODES_FILE,
                                    seed_files.read_seeds(runs[name] / seed_files.FILE))
        sizes = episodes.groupby("model").size()
        assert len(sizes) == models and sizes.nunique() == 1
    # the 25-demo run over six seeds: two exported runs pooled, each part's tables kept
    assert found["scarce"]["train_seeds"] == [0, 1, 2, 3, 4, 5]
    assert found["scarce"]["pooled_from"] == {"scarce": [0, 1, 2], "scarce_rep": [3, 4, 5]}
    parts = runs["scarce"] / pooling.PARTS_DIR
    pooled = pooling.pool_runs(sorted(p for p in parts.iterdir() if p.is_dir()))
    assert pooled[1].round(6).equals(seed_files.read_seeds(runs["scarce"] / seed_files.FILE).round(6))
    for name, folder in runs.items():
        table = seed_files.read_seeds(folder / seed_files.FILE)
        arms = table[table["model"] != EXPERT]
        assert set(arms["model"]) == set(found[name]["arms"]) >= {TAP, BC}
        assert (arms["seeds"] >= 3).all()
        assert all(len(seed_files.per_seed(v)) == s for v, s in zip(arms["per_seed"], arms["seeds"],
                                                              strict=True))
        paired = pd.read_csv(folder / "paired.csv", dtype={"train_seed": str})
        assert set(zip(paired["a"], paired["b"], strict=True)) == {
            (a, b) for a, b in ARM_PAIRS if {a, b} <= set(found[name]["arms"])}
        seeds = {str(t) for t in found[name]["train_seeds"]}
        assert seeds | {"pooled"} == set(paired["train_seed"])
        assert f"training seeds {', '.join(sorted(seeds))}" in seed_files.describe_run(
            folder / seed_files.RUN_FILE)
    curve = demo_curve.demo_curve(folders)
    points = curve.groupby(["task", "model"]).size()
    assert (points == 6).all() and set(points.index.get_level_values("model")) == {
        TAP, BC, PHI_ONLY}
    assert set(curve["stage1"]) == {"Stage 1 5,000 steps", "Stage 1 to R² 0.8",
                                    "Stage 1 to R² 0.8, shared-table demos",
                                    "Stage 1 5,000 steps per seed"}
    assert set(curve[curve["stage1"] == "Stage 1 5,000 steps"]["demos"]) == {25, 50, 200}
    # the --grounding run's shared-table scores: every arm over its seeds, the expert's check
    grounding = grounding.read_grounding(runs["grounding_r2"] / seed_files.GROUNDING_FILE)
    both = grounding[grounding["task"] == "all"].set_index("model")
    assert set(both.index) == {a for pair in ARM_PAIRS for a in pair} | {EXPERT}
    assert (both.drop(EXPERT)["seeds"] == 3).all() and both.loc[EXPERT, "lowest_pct"] == 100
    paired = pd.read_csv(runs["grounding_r2"] / "paired.csv", dtype={"train_seed": str})
    assert {"shared table, first move", "shared table, lowest point"} <= set(paired["episodes"])
