"""A few fixture episodes' features, and their action spread under 2 noisy copies (the stac
detector's), computed once per session into a temporary cache."""

from __future__ import annotations

import pytest
from synthetic import SPREAD, STORE, SUBSET

from tap_core.forecast.features import FeatureCache, store_features
from tap_core.forecast.labels import store_episodes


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
