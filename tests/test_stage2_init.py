"""Stage 2 really starts from Stage 1's weights, and what it does with Stage 1's action bounds."""

from __future__ import annotations

import pytest
import torch

from tap_core import checkpoint
from tap_core.errors import ConfigError
from tap_core.model import TapPolicy, action_bounds
from tap_core.train import build_datasets, build_policy, run_training
from tests.test_train import _cfg

BOUNDS = ("action_low", "action_high")


def test_stage2_starts_from_stage1_weights_and_takes_its_own_action_bounds(square_data, tmp_path):
    s1_policy, s1 = run_training(_cfg(square_data, tmp_path / "s1", steps=20), progress=False)
    cfg = _cfg(square_data, tmp_path / "s2", stage="behavior_cloning", init_from=str(s1))
    train_ds, _, _ = build_datasets(cfg, s1_policy.cfg.image_size)
    s2_policy = build_policy(cfg, train_ds)  # the policy the first Stage 2 step updates
    stage1 = checkpoint.load(s1).state_dict()
    stage2 = s2_policy.state_dict()
    assert set(stage1) == set(stage2)
    for name, tensor in stage1.items():
        if name not in BOUNDS:
            assert torch.equal(stage2[name], tensor), name
    # the bounds normalise Stage 2's own targets: they come from the demos, not from play
    low, high = action_bounds(torch.from_numpy(train_ds.actions()))
    assert torch.equal(s2_policy.action_low, low) and torch.equal(s2_policy.action_high, high)


def test_standard_bc_does_not_start_from_stage1(square_data, tmp_path):
    _, s1 = run_training(_cfg(square_data, tmp_path / "s1", steps=20), progress=False)
    cfg = _cfg(square_data, tmp_path / "bc", stage="behavior_cloning")
    train_ds, _, _ = build_datasets(cfg, 32)
    bc = build_policy(cfg, train_ds).state_dict()
    stage1 = checkpoint.load(s1).state_dict()
    assert any(not torch.equal(bc[k], v) for k, v in stage1.items() if k not in BOUNDS)


def test_reinit_keeps_stage1s_phi_and_starts_f_theta_and_the_head_as_a_fresh_model_would(
        square_data, tmp_path):
    """The phi-only ablation: phi (and psi) from Stage 1, f_theta and the head exactly a new
    model's of the same seed."""
    _, s1 = run_training(_cfg(square_data, tmp_path / "s1", steps=20), progress=False)
    cfg = _cfg(square_data, tmp_path / "phi", stage="behavior_cloning", init_from=str(s1),
               reinit=("f_theta", "head"))
    train_ds, _, _ = build_datasets(cfg, 32)
    policy = build_policy(cfg, train_ds)
    stage1 = checkpoint.load(s1)
    torch.manual_seed(cfg.seed)
    fresh = TapPolicy(stage1.cfg)
    for module in ("phi", "psi"):
        for name, tensor in getattr(stage1, module).state_dict().items():
            assert torch.equal(getattr(policy, module).state_dict()[name], tensor), name
    for module in ("f_theta", "head"):
        got, new, old = (getattr(m, module).state_dict() for m in (policy, fresh, stage1))
        assert all(torch.equal(got[k], new[k]) for k in got), module
        assert any(not torch.equal(got[k], old[k]) for k in got), module


def test_reinit_is_refused_without_init_from_or_for_an_unknown_module(square_data, tmp_path):
    with pytest.raises(ConfigError, match="give init_from"):
        _cfg(square_data, tmp_path, stage="behavior_cloning", reinit=("head",))
    with pytest.raises(ConfigError, match="unknown module"):
        _cfg(square_data, tmp_path, stage="behavior_cloning", init_from="x", reinit=("neck",))
