"""Attention defaults a researcher can publish: the target and layer are chosen on purpose and
recorded in every exported figure, the shared colour scale compares like with like, and the
parameter-randomisation sanity check keeps phi's temperature valid."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tap_core.attention.figures import attention_grid, grid_rows
from tap_core.attention.gradcam import (
    LAYER_DEFINITIONS,
    TARGET_DEFINITIONS,
    AttentionConfig,
    describe_attention,
    normalise_maps,
    percentile_scale,
)
from tap_core.attention.sanity import CASCADE, randomised_copy
from tests.attention.test_gradcam import BOTTOM_LEFT, TOP_RIGHT, make_episode, region_policy


def test_defaults_explain_the_translation_at_the_instruction_modulated_layer():
    cfg = AttentionConfig()
    assert cfg.target == "translation_norm" and cfg.layer == "feature_act"
    assert "FiLM" in LAYER_DEFINITIONS["feature_act"] and "gripper" in TARGET_DEFINITIONS[
        "translation_norm"]
    text = describe_attention(cfg, "per_map")
    assert "phi.feature_act" in text and "translation_norm" in text and "own maximum" in text
    for method in ("integrated_gradients", "occlusion"):  # pixels: no layer is named
        text = describe_attention(AttentionConfig(method=method), "per_map")
        assert "over the input pixels" in text and "phi." not in text


def test_shared_scale_is_each_models_99th_percentile():
    rng = np.random.default_rng(0)
    small = rng.random((5, 8, 8)).astype(np.float32)
    big = 40.0 * rng.random((5, 8, 8)).astype(np.float32)  # a model ~40 times larger raw
    scales = [percentile_scale(small), percentile_scale(big)]
    assert scales[0] == pytest.approx(np.percentile(small, 99))
    out = normalise_maps([small[0], big[0]], "shared", scales)
    assert out[0].max() > 0.5 and out[1].max() > 0.5  # neither is blanked by the other
    assert max(float(o.max()) for o in out) <= 1.0
    with pytest.raises(Exception, match="2 scales for 1 maps"):
        normalise_maps([small[0]], "shared", scales)


def _png_text(fig) -> str:
    """Every text drawn in the figure (titles, labels, caption)."""
    return " ".join(t.get_text() for t in fig.findobj(lambda a: hasattr(a, "get_text")))


@pytest.mark.parametrize("norm", ["per_map", "shared"])
def test_exported_grid_records_target_layer_and_scale(norm):
    models = {"Stage 1": region_policy(TOP_RIGHT, stage="inverse_dynamics"),
              "Stage 2": region_policy(BOTTOM_LEFT, seed=1, stage="behavior_cloning")}
    cfg = AttentionConfig(target="dim:2", layer="feature_layer")
    rows = grid_rows(models, [("ep", make_episode(4))], [0, 2], config=cfg)
    with torch.no_grad():  # make Stage 2's raw maps 40 times smaller than Stage 1's
        rows = [type(r)(r.label, r.frame, [r.maps[0] * 40.0, r.maps[1]]) for r in rows]
    fig = attention_grid(rows, list(models), norm, config=cfg)
    text = " ".join(_png_text(fig).split())
    assert "dim:2" in text and "phi.feature_layer" in text
    assert ("own maximum" if norm == "per_map" else "99th percentile") in text
    # no column is a blank frame: every overlay reaches the top of the colour scale
    overlays = [im.get_array() for ax in fig.axes for im in ax.get_images()[1:]]
    assert len(overlays) == 4 and min(float(np.max(o)) for o in overlays) > 0.5


def test_randomised_phi_keeps_a_positive_temperature():
    policy = region_policy()
    temps = [randomised_copy(policy, CASCADE, seed=s).phi.temperature.item()
             for s in range(20)]
    assert all(0.5 <= t <= 2.0 for t in temps) and len(set(temps)) > 1
