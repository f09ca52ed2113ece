"""Black-box occlusion maps: they find the pixels an action depends on, count their queries,
and read the same through a served policy as in process."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tap_core.attention.gradcam import AttentionConfig
from tap_core.attention.gradcam import gradcam as attention_gradcam
from tap_core.attention.occlusion import deletion_curve, occlusion, windows
from tap_core.checkpoint import load
from tap_core.errors import AnalysisError
from tap_core.policies import NativePolicy
from tap_core.policies.remote import RemotePolicy
from tap_core.policies.serve import serving
from tap_core.policies.user import CallablePolicy

TEXT = "put the carrot on the plate"
CKPT = Path(__file__).resolve().parents[2] / "fixtures" / "checkpoints"


def corner_policy(rgb, instruction=None, next_obs=None):
    """Acts on the red of the top-left 32 x 32 corner alone."""
    out = np.zeros((len(rgb), 7), np.float32)
    out[:, 0] = rgb[:, :32, :32, 0].mean(axis=(1, 2)) / 255
    return out


def frames(n=2, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, 128, 128, 3), dtype=np.uint8)


def test_occlusion_finds_the_pixels_the_action_reads_and_counts_its_queries():
    policy = CallablePolicy(corner_policy, name="corner")
    rgb = frames()
    rgb[:, :32, :32, 0] = 250  # far from the frame's mean: occluding it moves the action
    out = occlusion(policy, rgb, instruction=TEXT, window=16, stride=8)
    assert out.maps.shape == (2, 128, 128) and out.maps.dtype == np.float32
    assert (out.maps >= 0).all()
    # a window that does not touch the corner cannot move the action
    assert out.maps[:, 48:, :].max() == 0 and out.maps[:, :, 48:].max() == 0
    assert (out.maps[:, :32, :32] > 0).all()
    assert out.queries == 2 * (windows((128, 128)) + 2) and out.queries_per_map == 227
    curve = deletion_curve(policy, rgb, out.maps, instruction=TEXT)
    at = curve.set_index("fraction")
    assert at.loc[0.0, "attended"] == 0
    assert at.loc[0.05, "attended"] > 3 * at.loc[0.05, "random"]


def test_a_served_policy_gives_the_map_it_gives_in_process():
    local = NativePolicy(load(CKPT / "stage2.safetensors"))
    rgb = frames(1)
    here = occlusion(local, rgb, instruction=TEXT, window=32, stride=32)
    with serving(local) as url:
        there = occlusion(RemotePolicy(url), rgb, instruction=TEXT, window=32, stride=32)
    assert there.queries == here.queries == windows((128, 128), 32, 32) + 2
    # the server answers one frame at a time, in process they go 32 to a batch: rounding apart
    np.testing.assert_allclose(there.maps, here.maps, rtol=1e-3, atol=1e-3 * here.maps.max())
    assert here.maps.max() > 0


def test_a_window_that_does_not_fit_is_refused():
    policy = CallablePolicy(corner_policy, name="corner")
    with pytest.raises(AnalysisError, match="does not fit"):
        occlusion(policy, frames(1), instruction=TEXT, window=200)


def test_the_attention_pages_occlusion_reaches_a_policy_without_layers():
    """Occlusion on the Attention page (AttentionConfig method "occlusion") goes through
    `predict` for a policy that names no layer: a callable, a served policy."""
    policy = CallablePolicy(corner_policy, name="corner")
    rgb = frames(1)
    rgb[:, :32, :32, 0] = 250
    maps = attention_gradcam(policy, rgb, instruction=TEXT,
                             config=AttentionConfig(method="occlusion"))
    assert maps.shape == (1, 128, 128) and maps[:, 64:, 64:].max() == 0 and maps.max() > 0
    with pytest.raises(AnalysisError, match="supports Grad-CAM .* and occlusion"):
        attention_gradcam(policy, rgb, instruction=TEXT,
                          config=AttentionConfig(method="integrated_gradients"))


def test_a_black_box_gets_the_deletion_curve_and_is_told_why_its_weights_stay_as_they_are():
    """The Attention page's sanity checks on a policy without layers: the randomisation says
    it cannot be done here (the weights are elsewhere), the deletion curve runs on `predict`
    and finds the corner the policy reads."""
    from tap_core.data.episode import Episode
    from tap_core.views.attention import sanity_checks

    rgb = frames(3)
    rgb[:, :32, :32, 0] = 250
    ep = Episode(frames=rgb, actions=np.zeros((2, 7), np.float32),
                 states=np.zeros((3, 8), np.float32), instruction=TEXT)
    cfg = AttentionConfig(method="occlusion", occlusion_window=16, occlusion_stride=8)
    table, curve = sanity_checks(CallablePolicy(corner_policy, name="corner"), "stage2", ep,
                                 [0, 1], TEXT, cfg)
    assert list(table["randomised"]) == ["not measurable"]
    assert "plain callable" in table["why"].iloc[0]
    at = curve.set_index("fraction")
    assert at.loc[0.0, "attended"] == 0
    assert at.loc[0.05, "attended"] > 3 * at.loc[0.05, "random"]


class StateReader:
    """A black box that, like a served LeRobot ACT, refuses to act without the robot state;
    its action moves with the state and the corner's red."""

    name = "state_reader"
    reads_state = True

    def predict(self, rgb, instruction=None, next_obs=None, state=None):
        from tap_core.policies.base import PolicyInputError

        if state is None:
            raise PolicyInputError("state_reader reads the robot state; give state=")
        out = corner_policy(rgb)
        out[:, 1] = np.asarray(state)[:, 0]
        return out

    def attribution(self, layer=None):
        from tap_core.policies.base import AttributionUnavailable

        raise AttributionUnavailable("state_reader's layers are elsewhere")


def test_a_black_box_that_reads_the_state_gets_the_episodes_states_on_every_view():
    """The Attention page's maps, region masses and sanity checks pass each frame's stored
    robot state to a policy that reads it."""
    from tap_core.attention.gradcam import attend
    from tap_core.data.episode import Episode
    from tap_core.views.attention import sanity_checks

    rgb = frames(3)
    rgb[:, :32, :32, 0] = 250
    states = np.arange(24, dtype=np.float32).reshape(3, 8)
    ep = Episode(frames=rgb, actions=np.zeros((2, 7), np.float32), states=states,
                 instruction=TEXT)
    cfg = AttentionConfig(method="occlusion", occlusion_window=16, occlusion_stride=8)
    maps = attend(StateReader(), ep, [0, 1], kind="instruction", config=cfg)
    assert maps.shape == (2, 128, 128) and (maps[:, :32, :32] > 0).all()
    table, curve = sanity_checks(StateReader(), "stage2", ep, [0, 1], TEXT, cfg)
    assert list(table["randomised"]) == ["not measurable"]
    assert curve.set_index("fraction").loc[0.05, "attended"] > 0
