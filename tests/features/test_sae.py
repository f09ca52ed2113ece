"""The TopK dictionary: it learns planted sparse structure, keeps its invariants, round-trips."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tap_core.errors import ConfigError
from tap_core.features.metrics import reconstruction
from tap_core.features.sae import SaeConfig, load_sae, save_sae, train_sae


def planted(n: int = 4000, d: int = 16, m: int = 32, seed: int = 0) -> np.ndarray:
    """Rows that are sparse non-negative mixtures of m random directions plus an offset."""
    dirs = np.random.default_rng(123).normal(size=(m, d))  # the same directions every draw
    rng = np.random.default_rng(seed)
    codes = np.abs(rng.normal(size=(n, m))) * (rng.random((n, m)) < 4 / m)
    return (codes @ dirs + 2.0 + 0.01 * rng.normal(size=(n, d))).astype(np.float32)


@pytest.mark.parametrize("batch_topk", [False, True])
def test_a_dictionary_learns_planted_sparse_rows(batch_topk):
    x = planted()
    sae, losses = train_sae(x, SaeConfig(16, 64, 6, batch_topk, steps=300, batch_size=256),
                            progress=False)
    assert losses[-1] < 0.5 * losses[0]
    rec = reconstruction(sae, planted(seed=1))  # fresh rows of the same directions
    assert rec["fve"] > 0.8
    assert rec["l0"] <= (6 if not batch_topk else 12)
    norms = sae.w_dec.detach().norm(dim=1)
    assert torch.allclose(norms, torch.ones_like(norms), atol=1e-4)


def test_topk_keeps_exactly_k_and_codes_are_non_negative():
    sae, _ = train_sae(planted(), SaeConfig(16, 64, 5, steps=50), progress=False)
    z = sae.encode(torch.as_tensor(planted(200, seed=2)))
    assert ((z > 0).sum(1) <= 5).all() and (z >= 0).all()


def test_save_and_load_round_trip(tmp_path):
    sae, _ = train_sae(planted(), SaeConfig(16, 64, 4, steps=50), progress=False)
    save_sae(sae, tmp_path / "d" / "layer", {"model": "m"})
    back, meta = load_sae(tmp_path / "d" / "layer.safetensors")
    x = torch.as_tensor(planted(100, seed=3))
    assert meta == {"model": "m"}
    assert torch.allclose(back(x), sae(x), atol=0.05 * float(x.abs().max()))  # float16 weights


def test_bad_configs_and_files_are_refused(tmp_path):
    with pytest.raises(ConfigError):
        SaeConfig(16, 8, 9)
    with pytest.raises(ConfigError):
        train_sae(np.zeros((10, 5), np.float32), SaeConfig(16, 32, 4), progress=False)
    (tmp_path / "x.json").write_text('{"format": "other"}')
    with pytest.raises(ConfigError):
        load_sae(tmp_path / "x.safetensors")
