"""The SAE reconstruction error as a failure detector: it separates the forecast's synthetic
failures (their features drift from the successes'), and survives its files."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "forecast"))
from synthetic import dataset  # noqa: E402

from tap_core.forecast.detectors import make_detector  # noqa: E402
from tap_core.forecast.metrics import episode_score, roc_auc  # noqa: E402
from tap_core.forecast.trained import load_detector_file, save_detector, train_detector  # noqa: E402


def test_the_sae_score_separates_drifting_failures_and_round_trips(tmp_path):
    train, test = dataset(seed=0), dataset(seed=1)
    det = make_detector("sae", seed=0).fit(train)
    scores = det.score(test[0])
    assert scores.shape == (test[0].num_steps,) and np.isfinite(scores).all()
    auc = roc_auc([not e.success for e in test], [episode_score(det.score(e)) for e in test])
    assert auc > 0.9
    trained = train_detector(train, "sae", seed=0, fingerprint="f")
    back = load_detector_file(save_detector(trained, tmp_path))
    np.testing.assert_allclose(trained.curve(test[1])["score"], back.curve(test[1])["score"],
                               rtol=1e-5)
