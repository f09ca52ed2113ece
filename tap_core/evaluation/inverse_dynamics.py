"""How well a Stage 1 policy solves its own objective: predict a_t from (o_t, o_{t+1}).

`evaluate(policy, episodes)` runs the policy on every transition of held-out episodes
(batched) and reports, per action dimension (`ACTION_NAMES`, env units as the episodes store
them: translation in m, axis-angle rotation in rad, both world frame; the gripper an absolute
command in [0, 1]):

- r2 (with lo / hi, the 2.5 / 97.5 percentiles over bootstrap resamples of the episodes),
- median_abs_error and median_step (the median |a_t| of the dimension), shown in mm for the
  translation, degrees for the rotation and command units for the gripper,
- oracle_r2 (lo / hi): the learnable ceiling, a ridge map (`attention.probes.ridge_probe`,
  episode-grouped cross-validation) from what the proprioceptive state says happened between
  o_t and o_{t+1} (`ORACLE_FEATURES`) to a_t. a_t is the controller's *commanded* delta, so even
  the true displacement does not give it exactly (tracking lag, clipping, contacts).

A row "translation" pools dx, dy, dz: R² over the three (1 - summed squared error / summed
variance), the median norm of the translation error and of the translation step.
`sidecar_summary` turns the table into the small dict `tap evaluate-stage1 --write-sidecar`
stores under `inverse_dynamics` in the checkpoint's sidecar.
"""

from __future__ import annotations

import math
import warnings
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from tap_core.attention.probes import ridge_probe
from tap_core.constants import CONTROL_HZ
from tap_core.data.episode import Episode, list_episodes, read_episode, read_meta
from tap_core.errors import CheckpointError, DataError
from tap_core.model import ACTION_NAMES, Stage, frames_to_tensor
from tap_core.train import r2_scores

SIDECAR_KEY = "inverse_dynamics"  # where --write-sidecar stores the summary
TRANSLATION = "translation"  # the pooled dx, dy, dz row
TRANSLATION_DIMS = (0, 1, 2)
# display unit and factor from env units, per action dimension
UNITS = {0: ("mm", 1000.0), 1: ("mm", 1000.0), 2: ("mm", 1000.0),
         3: ("deg", 180.0 / math.pi), 4: ("deg", 180.0 / math.pi), 5: ("deg", 180.0 / math.pi),
         6: ("cmd", 1.0)}
ORACLE_FEATURES = ("ee_dx", "ee_dy", "ee_dz", "ee_drx", "ee_dry", "ee_drz",
                   "gripper_opening_t", "gripper_opening_t1")
COLUMNS = ("dim", "unit", "r2", "r2_lo", "r2_hi", "oracle_r2", "oracle_lo", "oracle_hi",
           "median_abs_error", "median_step", "transitions")


class WrongStageError(CheckpointError):
    """The checkpoint is not a Stage 1 (inverse_dynamics) policy."""


class NoEpisodesError(DataError):
    """No held-out episode fits the policy (none on disk, or all of another size or rate)."""


# ----------------------------------------------------------------------------- inputs
def check_stage1(policy, name: str = "the policy") -> None:
    """WrongStageError unless `policy` was trained with the inverse-dynamics objective."""
    stage = getattr(policy, "stage", None)
    if stage != Stage.INVERSE_DYNAMICS:
        raise WrongStageError(
            f"{name} is a {stage or 'stage-less'} checkpoint; the inverse-dynamics evaluation "
            f"needs a Stage 1 one (stage {Stage.INVERSE_DYNAMICS.value}), which reads o_t and "
            "o_{t+1}")


def policy_control_hz(policy) -> float:
    """The control rate the policy was trained at (its provenance; CONTROL_HZ if unrecorded)."""
    train_cfg = (getattr(policy, "provenance", None) or {}).get("train_config") or {}
    return float(train_cfg.get("control_hz") or CONTROL_HZ)


def load_episodes(root: str | Path, limit: int | None = None, *, image_size: int | None = None,
                  control_hz: float | None = None) -> tuple[list[tuple[str, Episode]], Counter]:
    """The first `limit` episodes under `root` (name order) that fit: at least one step, frames
    of `image_size`, actions at `control_hz`. Returns them with the skipped ones counted by
    reason; NoEpisodesError when none fits."""
    if limit is not None and limit < 1:
        raise NoEpisodesError(f"--episodes must be >= 1, got {limit}")
    paths = list_episodes(root)
    skipped: Counter = Counter()
    out: list[tuple[str, Episode]] = []
    for path in paths:
        if limit is not None and len(out) >= limit:
            break
        meta = read_meta(path)
        if meta.get("num_steps", 0) < 1:
            skipped["empty (no actions)"] += 1
        elif image_size and list(meta.get("image_shape", [])[:2]) != [image_size, image_size]:
            skipped[f"image size {meta.get('image_shape', [])[:2]} != {image_size}"] += 1
        elif control_hz and abs(float(meta.get("control_hz", 0)) - control_hz) > 1e-6:
            skipped[f"control rate {meta.get('control_hz')} Hz != {control_hz} Hz"] += 1
        else:
            out.append((path.name, read_episode(path)))
    if not out:
        why = "; ".join(f"{n} {r}" for r, n in skipped.items()) or "the folder holds none"
        raise NoEpisodesError(f"no episode under {root} to evaluate on ({why})")
    return out, skipped


# ----------------------------------------------------------------------------- predictions
def _pair_batches(episodes: Sequence[tuple[str, Episode]], batch_size: int
                  ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(o_t, o_{t+1}) uint8 batches of `batch_size` pairs across episodes, in order."""
    obs, nxt, held = [], [], 0
    for _, ep in episodes:
        frames = np.asarray(ep.frames)
        obs.append(frames[:-1])
        nxt.append(frames[1:])
        held += len(frames) - 1
        while held >= batch_size:
            a, b = np.concatenate(obs), np.concatenate(nxt)
            yield a[:batch_size], b[:batch_size]
            obs, nxt, held = [a[batch_size:]], [b[batch_size:]], held - batch_size
    if held:
        yield np.concatenate(obs), np.concatenate(nxt)


@torch.no_grad()
def predict_actions(policy, episodes: Sequence[tuple[str, Episode]], *, batch_size: int = 64,
                    progress: bool = True) -> np.ndarray:
    """The policy's a_t (N, 7), env units, for every transition of the episodes in order."""
    if batch_size < 1:
        raise DataError(f"batch_size must be >= 1, got {batch_size}")
    total = sum(ep.num_steps for _, ep in episodes)
    if hasattr(policy, "eval"):
        policy.eval()
    out = []
    with tqdm(total=total, desc="inverse dynamics", unit="pair", disable=not progress,
              dynamic_ncols=True) as bar:
        for obs, nxt in _pair_batches(episodes, batch_size):
            pred = policy.predict(frames_to_tensor(obs), next_obs=frames_to_tensor(nxt))
            out.append(np.asarray(pred, dtype=np.float64))
            bar.update(len(obs))
    return np.concatenate(out)


def oracle_features(episode: Episode) -> np.ndarray:
    """(T, 8) `ORACLE_FEATURES` from the proprioceptive state (tap_core.sim.env layout): the
    end effector's displacement from o_t to o_{t+1} (m), its rotation between them as a
    world-frame axis-angle (rad, the action's convention) and the gripper opening at both."""
    states = np.asarray(episode.states, dtype=np.float64)
    rot = Rotation.from_rotvec(states[:, 3:6])
    turn = (rot[1:] * rot[:-1].inv()).as_rotvec()
    return np.column_stack([states[1:, :3] - states[:-1, :3], turn, states[:-1, 6],
                            states[1:, 6]])


# ----------------------------------------------------------------------------- scores
def r2_per_dim(y: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """R² of each column; NaN for a column of negligible spread (`train.r2_scores`, the one
    rule `until_r2` judges by too)."""
    return r2_scores(y, pred)


def _pooled(r2: np.ndarray, y: np.ndarray) -> float:
    """R² over several columns at once, from each column's R² and variance (the columns
    with an R²)."""
    ss = ((y - y.mean(0)) ** 2).sum(0)
    keep = np.isfinite(r2) & (ss > 0)
    return float(1 - ((1 - r2[keep]) * ss[keep]).sum() / ss[keep].sum()) if keep.any() \
        else float("nan")


def _boot_r2(y: np.ndarray, pred: np.ndarray, groups: np.ndarray, n_boot: int, seed: int
             ) -> tuple[np.ndarray, np.ndarray]:
    """2.5 / 97.5 percentiles of each column's and the pooled translation R² over bootstrap
    resamples of whole episodes; columns 0..K-1 then the pooled one."""
    names = np.unique(groups)
    rows = [np.flatnonzero(groups == g) for g in names]
    rng = np.random.default_rng(seed)
    t = list(TRANSLATION_DIMS)
    boot = []
    for _ in range(n_boot):
        idx = np.concatenate([rows[i] for i in rng.integers(0, len(rows), len(rows))])
        r = r2_per_dim(y[idx], pred[idx])
        boot.append(np.r_[r, _pooled(r[t], y[idx][:, t])])
    if not boot:
        nan = np.full(y.shape[1] + 1, np.nan)
        return nan, nan
    with warnings.catch_warnings():  # a constant target has no R²: its bounds stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, hi = np.nanpercentile(np.array(boot), [2.5, 97.5], axis=0)
    return lo, hi


def oracle_r2(episodes: Sequence[tuple[str, Episode]], actions: np.ndarray, *,
              n_boot: int = 200, seed: int = 0) -> pd.DataFrame:
    """The linear ceiling: `ridge_probe` from `oracle_features` to a_t, every episode held out
    once; its dim, r2, lo, hi per action dimension (NaN where the action is constant)."""
    x = np.concatenate([oracle_features(ep) for _, ep in episodes])
    groups = np.concatenate([[name] * ep.num_steps for name, ep in episodes])
    return ridge_probe(x, actions, groups, n_boot=n_boot, seed=seed)


def evaluate(policy, episodes: Sequence[tuple[str, Episode]], *, batch_size: int = 64,
             n_boot: int = 200, seed: int = 0, progress: bool = True,
             predictions: np.ndarray | None = None) -> pd.DataFrame:
    """Stage 1's accuracy on `episodes` (name, Episode) beside the linear oracle: one row per
    action dimension and a pooled "translation" row (COLUMNS; see the module docstring).
    `predictions` (N, 7) skips the forward passes (they must follow the episodes' order)."""
    check_stage1(policy)
    if not episodes:
        raise NoEpisodesError("no episodes to evaluate on")
    names = [n for n, _ in episodes]
    if len(set(names)) < 2:
        raise NoEpisodesError(f"{len(set(names))} distinct episode(s); the oracle holds whole "
                              "episodes out and needs 2 or more")
    y = np.concatenate([np.asarray(ep.actions, dtype=np.float64) for _, ep in episodes])
    pred = predict_actions(policy, episodes, batch_size=batch_size, progress=progress) \
        if predictions is None else np.asarray(predictions, dtype=np.float64)
    if pred.shape != y.shape:
        raise DataError(f"{pred.shape} predictions for {y.shape} actions")
    groups = np.concatenate([[name] * ep.num_steps for name, ep in episodes])
    r2 = r2_per_dim(y, pred)
    lo, hi = _boot_r2(y, pred, groups, n_boot, seed)
    oracle = oracle_r2(episodes, y, n_boot=n_boot, seed=seed)
    oracle.loc[~np.isfinite(r2), ["r2", "lo", "hi"]] = np.nan  # no spread: no R² either
    err = np.abs(pred - y)
    rows = []
    for k, name in enumerate(ACTION_NAMES):
        unit, scale = UNITS[k]
        rows.append({"dim": name, "unit": unit, "r2": r2[k], "r2_lo": lo[k], "r2_hi": hi[k],
                     "oracle_r2": oracle["r2"][k], "oracle_lo": oracle["lo"][k],
                     "oracle_hi": oracle["hi"][k],
                     "median_abs_error": float(np.median(err[:, k])) * scale,
                     "median_step": float(np.median(np.abs(y[:, k]))) * scale,
                     "transitions": len(y)})
    t = list(TRANSLATION_DIMS)
    unit, scale = UNITS[0]
    rows.append({"dim": TRANSLATION, "unit": unit, "r2": _pooled(r2[t], y[:, t]),
                 "r2_lo": lo[-1], "r2_hi": hi[-1],
                 "oracle_r2": _pooled(oracle["r2"].to_numpy()[t], y[:, t]),
                 "oracle_lo": np.nan, "oracle_hi": np.nan,
                 "median_abs_error": float(np.median(np.linalg.norm(pred[:, t] - y[:, t],
                                                                    axis=1))) * scale,
                 "median_step": float(np.median(np.linalg.norm(y[:, t], axis=1))) * scale,
                 "transitions": len(y)})
    return pd.DataFrame(rows, columns=list(COLUMNS))


# ----------------------------------------------------------------------------- output
def _number(value, digits: int = 4):
    value = float(value)
    return round(value, digits) if math.isfinite(value) else None


def sidecar_summary(table: pd.DataFrame, **context) -> dict:
    """The table as a small JSON-safe dict (NaN as null) for the checkpoint's sidecar:
    `context` (command, data, seeds, ...) first, then one entry per dimension."""
    dims = {}
    for row in table.to_dict("records"):
        dims[row["dim"]] = {"unit": row["unit"], **{
            k: _number(row[k]) for k in COLUMNS if k not in ("dim", "unit", "transitions")}}
    return {**context, "transitions": int(table["transitions"].iloc[0]),
            "oracle_features": list(ORACLE_FEATURES), "dims": dims}


def format_table(table: pd.DataFrame) -> str:
    """The per-dimension table `tap evaluate-stage1` prints: model beside oracle."""

    def r2(v, lo, hi):
        if not math.isfinite(v):
            return "n/a (no spread)"
        return f"{v:7.3f}" + (f" [{lo:.2f}, {hi:.2f}]" if math.isfinite(lo) else "")

    head = f"{'dim':<12} {'R² model [95%]':<25} {'R² oracle [95%]':<25} {'median |err|':>12}" \
           f" {'median |a|':>12}"
    lines = [head, "-" * len(head)]
    for row in table.to_dict("records"):
        unit = row["unit"]
        lines.append(f"{row['dim']:<12} {r2(row['r2'], row['r2_lo'], row['r2_hi']):<25} "
                     f"{r2(row['oracle_r2'], row['oracle_lo'], row['oracle_hi']):<25} "
                     f"{row['median_abs_error']:>8.2f} {unit:<3} {row['median_step']:>8.2f} "
                     f"{unit}")
    return "\n".join(lines)
