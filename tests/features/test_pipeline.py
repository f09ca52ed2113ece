"""`tap features train`'s pipeline on synthetic frames with a tiny policy, the report read back,
and closed-loop steering in the sim: alpha 0 changes nothing, a large alpha moves the actions."""

from __future__ import annotations

import numpy as np
import pytest

from tap_core.features.data import EpisodeFrames
from tap_core.features.pipeline import FEATURES, RECON, TOP_FRAMES, Recipe, train_models
from tap_core.features.report import (
    candidates,
    dictionary,
    matching_table,
    report_markdown,
    tables,
)
from tap_core.features.steer import Intervention, paired, run
from tests.evaluation.test_robustness import tiny_checkpoint


def episode(i: int, steps: int = 8) -> EpisodeFrames:
    rng = np.random.default_rng(i)
    frames = rng.integers(0, 255, (steps + 1, 128, 128, 3), dtype=np.uint8)
    ee = np.cumsum(rng.normal(0, 0.01, (steps + 1, 3)), 0).astype(np.float32)
    return EpisodeFrames(f"uid{i}", i, "expert", ["push_pumpkin_left", "lift_block"][i % 2],
                         "standard", 30000 + i, bool(i % 2), "push the pumpkin to the left",
                         frames, ee, rng.uniform(0, 0.08, steps + 1).astype(np.float32),
                         np.zeros((steps + 1, 3), np.float32),
                         rng.normal(0, 0.01, (steps, 7)).astype(np.float32))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("features")
    ckpt = tiny_checkpoint(root / "bc", seed=1)
    recipe = Recipe(layers=("phi_map", "readout"), ks=(2, 4), expansion=2, steps=60,
                    max_rows=3000)
    recon, feats = train_models({"bc": str(ckpt)}, [episode(i) for i in range(6)],
                                root / "dicts", recipe, progress=False)
    return root / "dicts", ckpt, recon, feats


def test_train_writes_measured_and_described_dictionaries(trained):
    folder, _, recon, feats = trained
    assert {p.name for p in folder.iterdir()} >= {RECON, FEATURES, TOP_FRAMES, "run.json", "bc"}
    assert len(recon) == 4 and recon.groupby("layer")["kept"].sum().eq(1).all()
    assert recon["fve"].between(-1, 1).all() and (recon["l0"] <= recon["k"] + 1e-9).all()
    assert (recon["action_err"] >= 0).all() and (recon["mean_ablation_err"] >= 0).all()
    sae, meta = dictionary(folder, "bc", "readout")
    assert sae.cfg.d_in == 32 and meta["layer"] == "readout"
    assert len(feats[feats.layer == "readout"]) == sae.cfg.n_features
    back, _ = tables(folder)
    assert len(back) == len(recon)
    text = report_markdown(folder, n=2)
    assert "## Reconstruction" in text and "bc: top features" in text


def test_a_dictionary_matches_itself_and_random_directions_do_not(trained):
    folder = trained[0]
    table = matching_table(folder, [("bc", "bc")])
    assert set(table.layer) == {"phi_map", "readout"}
    assert (table.matched == 1.0).all() and (table.median_cosine > 0.999).all()
    assert (table.chance < 0.9).all()


def test_steering_in_closed_loop_is_paired_and_moves_the_action(trained):
    from tap_core.policies import NativePolicy

    folder, ckpt, _, feats = trained
    sae, _ = dictionary(folder, "bc", "readout")
    policy = NativePolicy.from_checkpoint(ckpt)
    live = feats[(feats.layer == "readout") & (feats.fires > 0)].iloc[0]
    zero = Intervention("readout", int(live.feature), "add", 0.0, float(live.typical))
    big = Intervention("readout", int(live.feature), "add", 200.0, 1.0)
    table = run(policy, {"readout": sae}, [zero, big], ["push_pumpkin_left"], episodes=1,
                progress=False)
    assert len(table) == 3 and set(table.condition) == {"none", zero.name, big.name}
    same = paired(table, zero.name, "a_dx")
    assert same["n"] == 1 and abs(same["delta"]) < 1e-6
    moved = [abs(paired(table, big.name, f"a_{n}")["delta"]) for n in ("dx", "dy", "dz")]
    assert max(moved) > 1e-3
    assert len(candidates(feats.assign(effective_episodes=10.0), "bc", 2)) >= 1


def test_the_cli_reports_and_refuses_a_bad_feature_spec(trained, capsys):
    from tap_core.cli import main

    folder = str(trained[0])
    assert main(["features", "report", "--dir", folder, "--top", "2"]) == 0
    assert "## Reconstruction (held-out episodes)" in capsys.readouterr().out
    for spec in ("readout:x:1", "nolayer:1:1", "readout:1:big"):
        assert main(["features", "steer", "--dir", folder, "--model", "bc",
                     "--feature", spec]) == 2
        assert "tap features: error:" in capsys.readouterr().err
    assert main(["features", "report", "--dir", folder + "/missing"]) == 2


def test_a_spatial_features_map_covers_the_frame_and_others_have_none(trained):
    from tap_core import checkpoint
    from tap_core.views.features import feature_map

    folder, ckpt, _, feats = trained
    policy = checkpoint.load(ckpt).eval()
    sae, _ = dictionary(folder, "bc", "phi_map")
    live = int(feats[(feats.layer == "phi_map") & (feats.fires > 0)].feature.iloc[0])
    cam = feature_map(policy, sae, episode(0), 0, "phi_map", live)
    assert cam.shape == (128, 128) and 0.0 <= cam.min() and cam.max() <= 1.0
    assert feature_map(policy, sae, episode(0), 0, "readout", live) is None
