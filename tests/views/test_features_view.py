"""tap_core.views.features beyond the Features page: what a steered side by side changed
(`deltas`), which dictionaries a page's policy has (`steering_target`, by the weights' bytes),
and one feature on any frame (`feature_on_frame`, the Attention page's), with named errors."""

from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest

from tap_core.errors import ConfigError
from tap_core.views import features as fviews
from tap_core.workspace import FIXTURES

FOLDER = FIXTURES / "features"
INSTRUCTION = "put the carrot on the plate"

needs_fixtures = pytest.mark.skipif(not (FOLDER / "reconstruction.csv").is_file(),
                                    reason="fixtures/features not produced yet")


def two_runs(v0, v1, grip=(0.03, 0.02), close=(40.0, 12.0), success=(True, False)):
    rows = [{"run": name, "success": s, "ee_vx": v[0], "ee_vy": v[1], "ee_vz": v[2],
             "ee_speed": float(np.linalg.norm(v)), "gripper": g, "gripper_v": 0.0,
             "first_close": c}
            for name, v, g, c, s in zip(("unsteered", "x#1 +4"), (v0, v1), grip, close, success,
                                        strict=True)]
    return pd.DataFrame(rows)


def test_deltas_are_steered_minus_unsteered_and_the_direction_an_angle():
    d = fviews.deltas(two_runs((0.01, 0.0, 0.0), (0.0, 0.02, 0.0))).set_index("quantity")
    assert d.loc[fviews.DELTAS["ee_vy"], "delta"] == pytest.approx(0.02)
    assert d.loc[fviews.DELTAS["ee_speed"], "delta"] == pytest.approx(0.01)
    assert d.loc[fviews.DELTAS["gripper"], "delta"] == pytest.approx(-0.01)
    assert d.loc[fviews.DELTAS["first_close"], "delta"] == -28.0
    assert d.loc[fviews.DELTAS["success"], "delta"] == -1.0
    assert d.loc[fviews.DELTAS["direction"], "delta"] == pytest.approx(90.0)
    same = fviews.deltas(two_runs((0.01, 0.01, 0.0), (0.03, 0.03, 0.0))).set_index("quantity")
    assert same.loc[fviews.DELTAS["direction"], "delta"] == pytest.approx(0.0, abs=1e-6)
    still = fviews.deltas(two_runs((0.0, 0.0, 0.0), (0.01, 0.0, 0.0))).set_index("quantity")
    assert np.isnan(still.loc[fviews.DELTAS["direction"], "delta"])  # no direction to compare
    with pytest.raises(ConfigError, match="two runs"):
        fviews.deltas(two_runs((0, 0, 0), (0, 0, 0)).iloc[:1])


@needs_fixtures
def test_steering_target_matches_a_copy_by_its_bytes_and_names_why_not(tmp_path):
    copy = tmp_path / "mine.safetensors"
    shutil.copy(FIXTURES / "checkpoints" / "bc.safetensors", copy)
    model, why = fviews.steering_target(str(copy), FOLDER)
    assert model == "standard_bc" and "bc.safetensors" in why
    assert fviews.steering_target(str(tmp_path / "mine"), FOLDER)[0] == "standard_bc"
    other = tmp_path / "other.safetensors"
    other.write_bytes(copy.read_bytes()[:-1] + b"\0")  # one byte changed: another checkpoint
    model, why = fviews.steering_target(str(other), FOLDER)
    assert model is None and "no dictionary" in why and "other.safetensors" in why
    for ref, said in (("expert", "no network to steer"),
                      ("qwen_fast:/models/tap-3b", "no model folder here"),
                      ("callable:pkg.mod:load@0", "not a native TAP policy"),
                      (str(tmp_path / "gone.safetensors"), "no checkpoint here")):
        model, why = fviews.steering_target(ref, FOLDER)
        assert model is None and said in why and "\n" not in why
    model, why = fviews.steering_target(str(copy), tmp_path / "empty")
    assert model is None and "holds no dictionaries" in why


@needs_fixtures
def test_a_feature_on_a_frame_and_its_named_errors():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (3, 128, 128, 3), dtype=np.uint8)
    table = fviews.feature_table(FOLDER, "tap_stage2", "phi_map")
    feature = int(table.feature.iloc[0])
    got = fviews.feature_on_frame(FOLDER, "tap_stage2", "phi_map", feature, frames, 1,
                                  INSTRUCTION)
    assert got.map.shape == (128, 128) and got.activation == pytest.approx(got.map.max())
    assert got.label == fviews.feature_label(table, feature) and got.typical > 0
    maps = fviews.feature_maps(FOLDER, "tap_stage2", "phi_map", feature, frames, INSTRUCTION)
    assert maps.shape == (2, 128, 128)  # the frames with a next one
    np.testing.assert_allclose(maps[1], got.map, rtol=1e-5, atol=1e-6)  # one batch, or one
    pooled = fviews.feature_on_frame(FOLDER, "tap_stage2", "readout",
                                     int(fviews.feature_table(FOLDER, "tap_stage2", "readout")
                                         .feature.iloc[0]), frames, 1, INSTRUCTION)
    assert pooled.map is None and pooled.activation >= 0
    # Stage 1 reads the next frame: the last frame has none
    stage1 = int(fviews.feature_table(FOLDER, "tap_stage1", "phi_map").feature.iloc[0])
    assert fviews.feature_on_frame(FOLDER, "tap_stage1", "phi_map", stage1, frames, 1,
                                   "").map.shape == (128, 128)
    with pytest.raises(ConfigError, match="not a frame of this episode"):
        fviews.feature_on_frame(FOLDER, "tap_stage1", "phi_map", stage1, frames, 2, "")
    with pytest.raises(ConfigError, match="reads an instruction"):
        fviews.feature_on_frame(FOLDER, "tap_stage2", "phi_map", feature, frames, 1, " ")
    with pytest.raises(ConfigError, match="no live feature 9999"):
        fviews.feature_on_frame(FOLDER, "tap_stage2", "phi_map", 9999, frames, 1, INSTRUCTION)
    kept_out = int(fviews.feature_table(FOLDER, "tap_stage2", "keypoints").feature.iloc[0])
    with pytest.raises(ConfigError, match="no dictionary for tap_stage2 / keypoints"):
        fviews.feature_on_frame(FOLDER, "tap_stage2", "keypoints", kept_out, frames, 1,
                                INSTRUCTION)  # in the tables, its file left out of fixtures


def test_a_grid_covers_any_frame_size_cell_by_cell():
    grid = np.arange(16.0).reshape(4, 4)
    up = fviews._upsample(grid, 10, 10)
    assert up.shape == (10, 10) and up[0, 0] == 0 and up[-1, -1] == 15
    np.testing.assert_array_equal(fviews._upsample(grid, 8, 8), np.kron(grid, np.ones((2, 2))))
