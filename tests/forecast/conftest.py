"""A few fixture episodes' features, and their action spread under 2 noisy copies (the stac
detector's), computed once per session into a temporary cache."""

from __future__ import annotations

import pytest

from tap_core.forecast.features import ConsistencyConfig, FeatureCache, store_features
from tap_core.forecast.labels import store_episodes
from tap_core.workspace import FIXTURES

STORE = f"sqlite:///{FIXTURES / 'results.db'}"
# tap_stage2: carrot on plate (1, 3, 5 succeed; 2, 4, 8 fail), pumpkin left (101-103 succeed);
# 601: the expert, which has no features to read
SUBSET = (1, 2, 3, 4, 5, 8, 101, 102, 103)
SPREAD = ConsistencyConfig(k=2)  # what `tap forecast ... --stac-copies 2` reads


@pytest.fixture(scope="session")
def fixture_rows():
    rows, labels, roots = store_episodes(STORE)
    return [r for r in rows if r["id"] in SUBSET], labels, roots


@pytest.fixture(scope="session")
def feature_cache(tmp_path_factory, fixture_rows):
    rows, _, roots = fixture_rows
    cache = FeatureCache(tmp_path_factory.mktemp("forecast-features"))
    feats, skipped = store_features(rows, roots, cache, progress=False, consistency=SPREAD)
    assert len(feats) == len(SUBSET) and skipped == []
    return cache, feats
