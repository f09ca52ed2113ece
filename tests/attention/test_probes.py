"""Representation probes on synthetic features with a known answer, and on a tiny policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tap_core.attention import probes
from tap_core.errors import AnalysisError


def test_a_linear_target_probes_near_one_and_noise_near_zero_held_out_by_episode():
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(10), 30)
    x = rng.normal(size=(300, 8))
    y = np.column_stack([x @ rng.normal(size=8), rng.normal(size=300)])
    table = probes.ridge_probe(x, y, groups, n_boot=200)
    assert table.loc[0, "r2"] > 0.99 and table.loc[0, "lo"] <= table.loc[0, "r2"] <= 1.0
    assert table.loc[1, "r2"] < 0.05 and table.loc[1, "lo"] < 0 < table.loc[1, "hi"] + 0.05


def test_grouping_keeps_an_episode_out_of_its_own_training_fold():
    """A target that is only an episode's identity cannot be predicted from held-out episodes,
    although it is perfectly predictable from features shared within each episode."""
    rng = np.random.default_rng(1)
    groups = np.repeat(np.arange(12), 20)
    codes = rng.normal(size=(12, 6))
    x = codes[groups] + 0.01 * rng.normal(size=(240, 6))
    y = rng.normal(size=12)[groups]
    assert probes.ridge_probe(x, y, groups, n_boot=50).loc[0, "r2"] < 0.3
    with pytest.raises(AnalysisError, match="2 or more episodes, got 1"):
        probes.ridge_probe(x, y, np.zeros(240), n_boot=10)
    with pytest.raises(AnalysisError, match="5 or more episodes, got 4"):
        probes.ridge_probe(x, y, np.repeat(np.arange(4), 60), n_boot=10,
                           min_episodes=probes.MIN_EPISODES)


def test_cka_is_one_under_rotation_and_within_task_cka_ignores_task_means():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(200, 5))
    q, _ = np.linalg.qr(rng.normal(size=(5, 5)))
    assert probes.linear_cka(x, 3.0 * x @ q) == pytest.approx(1.0)
    assert probes.linear_cka(x, rng.normal(size=(200, 5))) < 0.15
    tasks = np.repeat(["a", "b"], 100)
    shift = np.where(tasks[:, None] == "a", 50.0, -50.0)
    noise_a, noise_b = rng.normal(size=(200, 5)), rng.normal(size=(200, 5))
    # two unrelated feature sets that share only a large per-task offset
    assert probes.linear_cka(noise_a + shift, noise_b + shift) > 0.9
    assert probes.within_task_cka(noise_a + shift, noise_b + shift, tasks) < 0.15


def test_weight_distance_is_zero_for_a_copy_and_per_module_after_a_change():
    import copy

    from tap_core.model import TapConfig, TapPolicy

    torch.manual_seed(0)
    cfg = TapConfig(image_size=32, encoder_channels=(8, 8), feature_channels=8, token_grid=4,
                    d_model=16, n_heads=2)
    a = TapPolicy(cfg)
    b = copy.deepcopy(a)
    assert probes.weight_distance(b, a) == dict.fromkeys(probes.MODULES, 0.0)
    with torch.no_grad():
        for p in b.head.parameters():
            p.mul_(2.0)  # the head doubled: distance 1 from its reference, the rest 0
    got = probes.weight_distance(b, a)
    assert got["head"] == pytest.approx(1.0) and got["phi"] == got["f_theta"] == 0.0


def test_probe_and_cka_tables_run_on_policies_and_episodes():
    from tap_core.model import Stage, TapConfig, TapPolicy
    from tests.conftest import square_episode

    torch.manual_seed(0)
    cfg = TapConfig(image_size=32, encoder_channels=(8, 8), feature_channels=8, token_grid=4,
                    d_model=16, n_heads=2)
    rng = np.random.default_rng(0)
    eps = [(f"e{i}", square_episode(rng, instruction="move the square", source="expert",
                                    task="square")) for i in range(5)]
    stage1, bc = TapPolicy(cfg), TapPolicy(cfg)
    stage1.stage, bc.stage = Stage.INVERSE_DYNAMICS, Stage.BEHAVIOR_CLONING
    for policy in (stage1, bc):
        policy.eval()
    feats = probes.features(bc, eps[0][1])
    steps = eps[0][1].num_steps
    assert feats["phi_pooled"].shape == (steps, 8) and feats["keypoints"].shape == (steps, 16)
    assert feats["readout"].shape[0] == steps
    feats = probes.model_features({"stage1": stage1, "bc": bc}, eps)
    table = probes.probe_table(feats, eps, n_boot=20)
    assert set(table["model"]) == {"stage1", "bc"} and set(table["features"]) == set(
        probes.FEATURES)
    assert {"ee_pos", "gripper_opening", "action"} <= set(table["target"])
    assert (table["frames"] > 0).all()
    constant = table["target"] == "gripper_opening"  # the square's gripper never moves: no R²
    assert table.loc[constant, "r2"].isna().all()
    assert (table.loc[~constant, "lo"] <= table.loc[~constant, "hi"]).all()
    cka = probes.cka_table(feats, eps)
    assert len(cka) == 1 and -1e-9 <= cka["within_task_cka"].iloc[0] <= 1 + 1e-9


def test_tap_probe_writes_its_tables_and_figure(tmp_path, capsys):
    from tap_core import checkpoint
    from tap_core.cli import main
    from tap_core.data.episode import write_episode
    from tap_core.model import Stage, TapConfig, TapPolicy
    from tap_core.sim import CATEGORIES
    from tests.conftest import square_episode

    rng = np.random.default_rng(3)
    for i in range(5):
        ep = square_episode(rng, instruction="move the square", source="expert", task="square")
        seg = np.where(ep.frames[..., 0] > 0, CATEGORIES.index("target"), 0).astype(np.uint8)
        seg[:, :3, :3] = CATEGORIES.index("gripper")
        ep.seg = seg
        write_episode(tmp_path / "data", ep, name=f"ep-{i}")
    torch.manual_seed(1)  # "random:" draws seed 0: another init, as a trained model's is
    policy = TapPolicy(TapConfig(image_size=32, encoder_channels=(8, 8), feature_channels=8,
                                 token_grid=4, d_model=16, n_heads=2))
    policy.stage = Stage.BEHAVIOR_CLONING
    path = checkpoint.save(policy, tmp_path / "bc")
    policy.stage = Stage.INVERSE_DYNAMICS  # a Stage 1 whose own objective is not measured
    stage1 = checkpoint.save(policy, tmp_path / "s1")
    out = tmp_path / "out"
    assert main(["probe", f"bc={path}", f"floor=random:{path}", f"s1={stage1}", "--episodes",
                 str(tmp_path / "data"), "--out", str(out), "--boot", "20",
                 "--reference", f"floor=random:{path}"]) == 0
    printed = capsys.readouterr().out
    assert "5 episodes, 100 frames" in printed and "target_px" in printed
    assert ("s1: held-out inverse dynamics R² dx/dy/dz (oracle): not measured (tap "
            "evaluate-stage1 --write-sidecar); no R² rule: ? steps" in printed
            and "bc: held-out" not in printed and "floor: held-out" not in printed)
    for name in ("probes.csv", "cka.csv", "weights.csv", "probes.png"):
        assert (out / name).stat().st_size > 0
    import pandas as pd

    weights = pd.read_csv(out / "weights.csv")
    assert list(weights["model"]) == ["bc", "s1"]  # a model is not measured against itself
    assert (weights[list(probes.MODULES)] > 0).all(axis=None)
    assert main(["probe", "bc"]) == 2  # not NAME=PATH: one named error


def test_the_weight_table_measures_from_the_redrawn_initialisation_and_between_models():
    from tap_core.model import TapConfig, TapPolicy
    from tests.conftest import SMALL_MODEL

    torch.manual_seed(3)
    fresh = TapPolicy(TapConfig(**SMALL_MODEL))  # as training of seed 3 starts
    fresh.provenance = {"train_config": {"seed": 3}}
    moved = TapPolicy(TapConfig(**SMALL_MODEL))
    moved.load_state_dict(fresh.state_dict())
    with torch.no_grad():
        moved.head.net[0].weight.add_(1.0)  # only the head changes
    moved.provenance = {"train_config": {"seed": "3"}}  # not an integer: no initialisation row
    table = probes.weight_table({"fresh": fresh, "moved": moved}).set_index(["model", "reference"])
    assert list(table.index) == [("fresh", "initialisation (seed 3)"), ("fresh", "moved"),
                                 ("moved", "fresh")]
    assert (table.loc[("fresh", "initialisation (seed 3)")] == 0).all()
    between = table.loc[("moved", "fresh")]
    assert between["head"] > 0 and (between[["phi", "psi", "f_theta"]] == 0).all()
