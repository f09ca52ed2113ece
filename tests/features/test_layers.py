"""The layer hooks: an identity edit leaves the action alone, an edit reaches it, captures have
the layers' shapes, for Stage 1 and Stage 2 policies."""

from __future__ import annotations

import pytest
import torch

from tap_core.features.layers import LAYERS, capture, edited, forward, width
from tap_core.model import Stage, TapConfig, TapPolicy, Vocabulary

TINY = TapConfig(image_size=32, encoder_channels=(8, 8), feature_channels=8, token_grid=2,
                 d_model=16, n_layers=1, n_heads=2, head_hidden=16)


def tiny(stage: Stage) -> TapPolicy:
    torch.manual_seed(0)
    policy = TapPolicy(TINY, Vocabulary(["push", "the", "block"]))
    policy.stage = stage
    with torch.no_grad():  # FiLM away from identity, so the instruction matters
        policy.psi.film.weight.normal_(0, 0.3)
    return policy.eval()


def goal(policy: TapPolicy, n: int):
    if policy.stage == Stage.INVERSE_DYNAMICS:
        return torch.rand(n, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    return ["push the block"] * n


@pytest.mark.parametrize("stage", [Stage.INVERSE_DYNAMICS, Stage.BEHAVIOR_CLONING])
def test_capture_shapes_and_identity_edits(stage):
    policy = tiny(stage)
    obs = torch.rand(3, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    rows, actions = capture(policy, obs, goal(policy, 3))
    assert rows["phi_map"].shape == (3, TINY.feature_grid ** 2, 8)
    for layer in LAYERS[1:]:
        assert rows[layer].shape == (3, width(policy, layer))
    assert torch.allclose(rows["phi_pooled"], rows["phi_map"].mean(1), atol=1e-5)
    for layer in LAYERS:
        with edited(policy, layer, lambda r: r.clone()):
            assert torch.allclose(forward(policy, obs, goal(policy, 3)), actions, atol=1e-6)
        with edited(policy, layer, lambda r: r + 3.0):
            moved = forward(policy, obs, goal(policy, 3))
        assert not torch.allclose(moved, actions, atol=1e-4), layer
    assert torch.allclose(forward(policy, obs, goal(policy, 3)), actions)  # hooks removed


def test_a_pooled_edit_shifts_the_mean_and_leaves_the_keypoints():
    policy = tiny(Stage.BEHAVIOR_CLONING)
    obs = torch.rand(2, 3, 32, 32)
    shift = torch.arange(8.0)
    with edited(policy, "phi_pooled", lambda r: r + shift):
        rows, _ = capture(policy, obs, goal(policy, 2))
    plain, _ = capture(policy, obs, goal(policy, 2))
    assert torch.allclose(rows["keypoints"], plain["keypoints"], atol=1e-5)
    # the capture hook sits after the edit: the readout moved, the captured map did not
    assert not torch.allclose(rows["readout"], plain["readout"], atol=1e-4)
