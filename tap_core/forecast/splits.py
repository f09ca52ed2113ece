"""How episodes are split for a detector: train (fits the detector and the band's modulation),
calibration (held-out successes that set the band's width) and test.

- `unseen_task`: SAFE's multitask split, leave one task out: the detector never saw the task
  it is tested on; the calibration successes are the training tasks' held out.
- `within_task`: stratified k-fold over (task, outcome): the same tasks in train and test.
- `unseen_scenario`: train and calibrate on the standard scenario (every task), test on each
  perturbation scenario: the detector and its band never saw the background, viewpoint,
  distractors or initial states it is tested under.

Per fold, the training successes are halved at random (`cal_frac`) into training and
calibration; failures all train. Every draw comes from `seed`, recorded with the results."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, get_args

import numpy as np

from tap_core.errors import AnalysisError

if TYPE_CHECKING:
    from tap_core.forecast.features import EpisodeFeatures

Split = Literal["unseen_task", "within_task", "unseen_scenario"]
SPLITS: tuple[str, ...] = get_args(Split)
STANDARD = "standard"  # the scenario unseen_scenario trains on


@dataclass
class Fold:
    """One fold's episodes (indices into the list it was drawn from)."""

    name: str  # the held-out task, or "fold k"
    train: list[int]
    cal: list[int]
    test: list[int]


def split_calibration(idx: Sequence[int], episodes: Sequence[EpisodeFeatures], cal_frac: float,
                 rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """The training part split into (train, calibration successes)."""
    ok = [i for i in idx if episodes[i].success]
    rng.shuffle(ok)
    n_cal = int(round(cal_frac * len(ok)))
    cal = sorted(ok[:n_cal])
    return sorted(set(idx) - set(cal)), cal


def unseen_task_folds(episodes: Sequence[EpisodeFeatures], seed: int = 0,
                      cal_frac: float = 0.5) -> list[Fold]:
    """One fold per task: test on it, train and calibrate on the others."""
    rng = np.random.default_rng(seed)
    tasks = sorted({e.task for e in episodes})
    if len(tasks) < 2:
        raise AnalysisError(f"an unseen-task split needs 2 or more tasks, got {tasks}")
    folds = []
    for task in tasks:
        test = [i for i, e in enumerate(episodes) if e.task == task]
        rest = [i for i, e in enumerate(episodes) if e.task != task]
        train, cal = split_calibration(rest, episodes, cal_frac, rng)
        folds.append(Fold(task, train, cal, test))
    return folds


def within_task_folds(episodes: Sequence[EpisodeFeatures], seed: int = 0, k: int = 5,
                      cal_frac: float = 0.5) -> list[Fold]:
    """k folds stratified by (task, outcome): each episode tested once."""
    rng = np.random.default_rng(seed)
    fold_of = np.zeros(len(episodes), int)
    strata: dict[tuple, list[int]] = {}
    for i, e in enumerate(episodes):
        strata.setdefault((e.task, e.success), []).append(i)
    offset = 0
    for key in sorted(strata):
        idx = np.array(strata[key])
        rng.shuffle(idx)
        fold_of[idx] = (np.arange(len(idx)) + offset) % k  # round robin, continued
        offset += len(idx)
    folds = []
    for f in range(k):
        test = [int(i) for i in np.flatnonzero(fold_of == f)]
        rest = [int(i) for i in np.flatnonzero(fold_of != f)]
        train, cal = split_calibration(rest, episodes, cal_frac, rng)
        folds.append(Fold(f"fold {f}", train, cal, test))
    return folds


def unseen_scenario_folds(episodes: Sequence[EpisodeFeatures], seed: int = 0,
                          cal_frac: float = 0.5) -> list[Fold]:
    """One fold per perturbation scenario: test on its episodes; train and calibrate on the
    standard scenario's, one draw shared by every fold (so one detector serves them all)."""
    rng = np.random.default_rng(seed)
    standard = [i for i, e in enumerate(episodes) if e.scenario == STANDARD]
    others = sorted({e.scenario for e in episodes} - {STANDARD})
    if not standard or not others:
        raise AnalysisError("an unseen-scenario split needs standard-scenario episodes and "
                            f"perturbed ones, got scenarios {sorted({e.scenario for e in episodes})}")
    train, cal = split_calibration(standard, episodes, cal_frac, rng)
    return [Fold(s, train, cal, [i for i, e in enumerate(episodes) if e.scenario == s])
            for s in others]


def make_folds(split: str, episodes: Sequence[EpisodeFeatures], seed: int = 0) -> list[Fold]:
    """The folds of `split` (SPLITS)."""
    if split == "unseen_task":
        return unseen_task_folds(episodes, seed)
    if split == "within_task":
        return within_task_folds(episodes, seed)
    if split == "unseen_scenario":
        return unseen_scenario_folds(episodes, seed)
    raise AnalysisError(f"unknown split {split!r}; choose from {', '.join(SPLITS)}")
