"""Generic Grad-CAM over the Policy interface: for the native TapPolicy it equals captum's
LayerGradCam (and the project's attention module, wherever the refactor has put it)."""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import pytest
import torch
from captum.attr import LayerAttribution, LayerGradCam

from tap_core.checkpoint import load
from tap_core.errors import AnalysisError
from tap_core.model import frames_to_tensor
from tap_core.policies import NativePolicy
from tap_core.policies.attribution import action_scalar, gradcam, parse_target
from tap_core.policies.native import DEFAULT_LAYER

CKPT = Path(__file__).resolve().parents[2] / "fixtures" / "checkpoints"
TARGETS = ["action_direction", "translation_norm", "gripper", "dim:0", "-dim:5"]
TEXT = "put the carrot on the plate"


def frames(n: int = 3, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 128, 128, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def policies():
    return {name: NativePolicy(load(CKPT / f"{name}.safetensors")) for name in ("stage1", "stage2")}


def goal(name: str, n: int = 3) -> dict:
    return {"next_obs": frames(n, seed=1)} if name == "stage1" else {"instruction": [TEXT] * n}


def captum_reference(policy: NativePolicy, rgb, target, **g) -> np.ndarray:
    """Grad-CAM as tap_core's attention module computes it, written out with captum."""
    model = policy.model

    class Scalar(torch.nn.Module):
        def forward(self, obs, nxt, ids):
            return action_scalar(model(obs, nxt, ids), target)

    obs = frames_to_tensor(rgb)
    nxt = frames_to_tensor(g["next_obs"]) if "next_obs" in g else None
    ids = model.encode_instruction(g["instruction"]) if "instruction" in g else None
    cam = LayerGradCam(Scalar(), getattr(model.phi, DEFAULT_LAYER)).attribute(
        obs, additional_forward_args=(nxt, ids), relu_attributions=True)[: obs.shape[0]]
    cam = LayerAttribution.interpolate(cam, (128, 128), interpolate_mode="bilinear")
    return cam[:, 0].clamp_min(0.0).detach().numpy()


@pytest.mark.parametrize("name", ["stage1", "stage2"])
@pytest.mark.parametrize("target", TARGETS)
def test_native_gradcam_equals_captum(policies, name, target):
    rgb = frames()
    maps = gradcam(policies[name], rgb, target=target, **goal(name))
    assert maps.shape == (3, 128, 128) and maps.dtype == np.float32 and (maps >= 0).all()
    assert maps.max() > 0
    np.testing.assert_allclose(maps, captum_reference(policies[name], rgb, target, **goal(name)),
                               rtol=1e-5, atol=1e-7)


def _legacy_gradcam():
    for mod in ("tap_core.attention.gradcam", "tap_core.attention", "tap_core.analysis.attention"):
        try:
            fn = getattr(importlib.import_module(mod), "gradcam", None)
        except ImportError:
            continue
        if fn is not None:
            return fn
    return None


@pytest.mark.parametrize("name", ["stage1", "stage2"])
def test_native_gradcam_equals_the_attention_module(policies, name):
    legacy = _legacy_gradcam()
    if legacy is None:
        pytest.skip("the attention module is not importable (mid-refactor)")
    rgb = frames()
    for target in ("action_direction", "gripper"):
        ours = gradcam(policies[name], rgb, target=target, **goal(name))
        theirs = legacy(policies[name].model, rgb, target=target, **goal(name))
        np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-7)


def test_chunks_float_input_and_env_units(policies):
    p = policies["stage2"]
    rgb = frames(5)
    whole = gradcam(p, rgb, instruction=TEXT)
    np.testing.assert_allclose(gradcam(p, rgb, instruction=TEXT, batch_size=2), whole,
                               rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(gradcam(p, frames_to_tensor(rgb), instruction=TEXT), whole,
                               rtol=1e-6, atol=1e-8)
    env = gradcam(p, rgb, instruction=TEXT, action_space="env", target="dim:0")
    assert env.shape == whole.shape and (env >= 0).all()
    coarse = gradcam(p, rgb, instruction=TEXT, layer="stem.2", size=(64, 64))
    assert coarse.shape == (5, 64, 64)


def test_gradcam_refuses_an_unknown_target_layer_or_action_space(policies):
    with pytest.raises(AnalysisError, match="unknown target"):
        gradcam(policies["stage1"], frames(1), next_obs=frames(1), target="speed")
    with pytest.raises(AnalysisError, match="unknown layer"):
        gradcam(policies["stage1"], frames(1), next_obs=frames(1), layer="head")
    with pytest.raises(AnalysisError, match="action_space"):
        gradcam(policies["stage1"], frames(1), next_obs=frames(1), action_space="metres")
    assert parse_target("-dim:3") == ("dim", 3, -1.0)
