"""tap_core.train.build_datasets: the validation dataset reads the episodes at cfg.control_hz,
like the training dataset (it used to fall back to 5 Hz and refuse other rates)."""

from __future__ import annotations

import numpy as np

from tap_core.data.episode import write_episode
from tap_core.train import TrainConfig, build_datasets
from tests.conftest import square_episode


def test_validation_split_honours_control_hz(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(10):
        ep = square_episode(rng, steps=6)
        ep.control_hz = 10.0
        write_episode(tmp_path / "d", ep, name=f"play-{i:03d}")
    cfg = TrainConfig(data=[str(tmp_path / "d")], control_hz=10.0, val_fraction=0.3)
    train, val, full = build_datasets(cfg, image_size=32)
    assert val is not None and len(val.episodes) == 3 and len(train.episodes) == 7
    assert sorted(train.episodes + val.episodes) == sorted(full.episodes)
    assert val.skipped.total == 0
