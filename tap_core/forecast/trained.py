"""A detector trained for one policy, with its conformal bands, as files: `<arm>-<detector>.npz`
(the detector's arrays under `det/`, each band's mu, sigma and h under `band/<alpha>/`) and a
`.json` sidecar (detector, arm, the checkpoint's fingerprint the features came from, the seed,
the counts it was fit on). Plain arrays and JSON: nothing is unpickled."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tap_core.errors import AnalysisError
from tap_core.forecast.conformal import ALPHAS, Band, fit_band
from tap_core.forecast.detectors import Detector, load_detector, make_detector
from tap_core.forecast.features import EpisodeFeatures
from tap_core.forecast.metrics import first_alarm
from tap_core.forecast.protocol import cutoffs
from tap_core.forecast.splits import split_calibration


@dataclass
class TrainedDetector:
    """A fitted detector of one arm and its bands per alpha."""

    detector: Detector
    arm: str
    bands: dict[float, Band]
    meta: dict[str, Any] = field(default_factory=dict)

    def curve(self, episode: EpisodeFeatures) -> dict[str, Any]:
        """The episode's step scores, each alpha's threshold and first alarm step."""
        s = self.detector.score(episode)
        out: dict[str, Any] = {"score": s}
        for a, band in self.bands.items():
            thr = band.threshold(len(s))
            out[f"threshold_{a:g}"], out[f"alarm_{a:g}"] = thr, first_alarm(s, thr)
        return out


def train_detector(episodes: Sequence[EpisodeFeatures], name: str, seed: int = 0,
                   cal_frac: float = 0.5, alphas: Sequence[float] = ALPHAS,
                   fingerprint: str = "") -> TrainedDetector:
    """Fit `name` on one arm's episodes, a random `cal_frac` of the successes held out (drawn
    from `seed`) to calibrate its bands."""
    arms = {e.model for e in episodes}
    if len(arms) != 1:
        raise AnalysisError(f"a detector reads one policy's features; got arms {sorted(arms)}")
    train, cal = split_calibration(range(len(episodes)), episodes, cal_frac,
                              np.random.default_rng(seed))
    det = make_detector(name, seed).fit([episodes[i] for i in train])
    horizon = cutoffs(episodes)
    train_ok = [det.score(episodes[i]) for i in train if episodes[i].success]
    cal_curves = [det.score(episodes[i])[: horizon.get(episodes[i].task)] for i in cal]
    bands = {a: fit_band(train_ok, cal_curves, a) for a in alphas}
    meta = {"detector": name, "arm": arms.pop(), "seed": seed, "cal_frac": cal_frac,
            "fingerprint": fingerprint, "features": episodes[0].part_names,
            "n_train": len(train), "n_train_failures": sum(not episodes[i].success for i in train),
            "n_cal": len(cal), "tasks": sorted({e.task for e in episodes})}
    return TrainedDetector(det, meta["arm"], bands, meta)


def save_detector(trained: TrainedDetector, folder: str | os.PathLike) -> Path:
    """Write `<folder>/<arm>-<detector>.npz` and its .json; returns the .npz path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{trained.arm}-{trained.detector.name}.npz"
    arrays = {f"det/{k}": np.asarray(v) for k, v in trained.detector.state().items()}
    for a, band in trained.bands.items():
        arrays |= {f"band/{a:g}/mu": band.mu, f"band/{a:g}/sigma": band.sigma,
                   f"band/{a:g}/h": np.array(band.h), f"band/{a:g}/n_cal": np.array(band.n_cal)}
    np.savez_compressed(path, **arrays)
    meta = {**trained.meta, "alphas": [float(a) for a in trained.bands]}
    path.with_suffix(".json").write_text(json.dumps(meta, indent=1))
    return path


def load_detector_file(path: str | os.PathLike) -> TrainedDetector:
    """A detector written by `save_detector`."""
    path = Path(path).with_suffix(".npz")
    try:
        meta = json.loads(path.with_suffix(".json").read_text())
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as err:
        raise AnalysisError(f"forecast detector {path} is unreadable: {err}") from err
    state = {k[4:]: v for k, v in arrays.items() if k.startswith("det/")}
    bands = {}
    for a in meta.get("alphas", []):
        tag = f"band/{a:g}"
        bands[float(a)] = Band(arrays[f"{tag}/mu"], arrays[f"{tag}/sigma"],
                               float(arrays[f"{tag}/h"]), float(a), int(arrays[f"{tag}/n_cal"]))
    return TrainedDetector(load_detector(meta["detector"], state), meta["arm"], bands, meta)
