"""Attention measured against the scene's segmentation.

`region_mass` turns a map into the share of attention per segmentation category, the pointing
game asks whether the peak lies on the gripper or the target, and `summarize_masses`
aggregates many frames with bootstrap 95% intervals beside each category's chance level (its
pixel share).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from tap_core.attention.gradcam import AttentionConfig, attend
from tap_core.data.episode import Episode
from tap_core.errors import AnalysisError
from tap_core.model import TapPolicy
from tap_core.sim import CATEGORIES

POINTING_HITS = ("gripper", "target")


# ----------------------------------------------------------------------------- frames
def approach_frame(segs: np.ndarray) -> int | None:
    """The frame where the gripper approaches the target, from the segmentation alone: the
    first frame whose gripper-to-target distance (between their pixel centroids) has closed
    half of the way from the first frame's to the episode's closest; None when the gripper
    and the target are never both in view (a play episode has no target)."""
    segs = np.asarray(segs)
    gripper, target = CATEGORIES.index("gripper"), CATEGORIES.index("target")
    dist = np.full(len(segs), np.nan)
    for t, seg in enumerate(segs):
        g, o = np.argwhere(seg == gripper), np.argwhere(seg == target)
        if len(g) and len(o):
            dist[t] = float(np.linalg.norm(g.mean(0) - o.mean(0)))
    seen = np.flatnonzero(np.isfinite(dist))
    if not len(seen):
        return None
    start, closest = dist[seen[0]], np.nanmin(dist)
    halfway = seen[dist[seen] <= (start + closest) / 2]
    return int(halfway[0])


# ----------------------------------------------------------------------------- region mass
def _check_seg(cams: np.ndarray, segs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cams, segs = np.asarray(cams, dtype=np.float64), np.asarray(segs)
    if cams.ndim == 2:
        cams, segs = cams[None], segs[None] if segs.ndim == 2 else segs
    if cams.shape != segs.shape:
        raise AnalysisError(f"attention map {cams.shape} and segmentation {segs.shape} differ "
                            "in shape")
    if segs.size and (segs.min() < 0 or segs.max() >= len(CATEGORIES)):
        raise AnalysisError(f"segmentation ids must be in 0..{len(CATEGORIES) - 1} "
                            f"({', '.join(CATEGORIES)}), got {int(segs.min())}..{int(segs.max())}")
    return cams, segs.astype(np.int64)


def region_masses(cams: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """(B, K) share of positive attention per category (rows sum to 1; NaN for an empty map)."""
    cams, segs = _check_seg(cams, segs)
    pos = np.clip(cams, 0.0, None).reshape(len(cams), -1)
    ids = segs.reshape(len(segs), -1)
    k = len(CATEGORIES)
    out = np.stack([np.bincount(i, weights=w, minlength=k) for i, w in zip(ids, pos, strict=True)])
    total = out.sum(1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, out / total, np.nan)


def region_mass(cam: np.ndarray, seg: np.ndarray) -> dict[str, float]:
    """Share of positive attention per category {name: share}, summing to 1.

    A batch (B, H, W) gives the mean of the per-frame shares (each frame weighs the same)."""
    rows = region_masses(cam, seg)
    valid = rows[~np.isnan(rows).any(1)]
    if not len(valid):
        raise AnalysisError("the attention map has no positive mass, so it has no region shares")
    return dict(zip(CATEGORIES, valid.mean(0).tolist(), strict=True))


def frame_masses(cam: np.ndarray, seg: np.ndarray) -> dict[str, float]:
    """One frame's region shares {name: share}; NaN everywhere when the map has no positive
    mass (a table row that says so, where `region_mass` refuses)."""
    return dict(zip(CATEGORIES, region_masses(cam[None], seg[None])[0].tolist(), strict=True))


def map_shift(a: np.ndarray, b: np.ndarray) -> float:
    """How far attention moved between two maps of one frame: the total-variation distance of
    their positive parts, each scaled to sum 1 (0: the same place, 1: disjoint places). NaN
    when either map has no positive mass."""
    p, q = (np.clip(np.asarray(m, np.float64), 0.0, None).ravel() for m in (a, b))
    if p.shape != q.shape:
        raise AnalysisError(f"maps of shapes {np.shape(a)} and {np.shape(b)} do not compare")
    if p.sum() <= 0 or q.sum() <= 0:
        return float("nan")
    return float(0.5 * np.abs(p / p.sum() - q / q.sum()).sum())


def chance_levels(segs: np.ndarray) -> dict[str, float]:
    """Each category's mean share of pixels: the region mass of a uniform map."""
    segs = np.asarray(segs)
    return region_mass(np.ones(segs.shape, dtype=np.float32), segs)


def peak_categories(cams: np.ndarray, segs: np.ndarray, tolerance: int = 0) -> list[set[int]]:
    """Categories within `tolerance` pixels (Chebyshev) of each map's peak."""
    cams, segs = _check_seg(cams, segs)
    out = []
    for cam, seg in zip(cams, segs, strict=True):
        r, c = np.unravel_index(int(np.argmax(cam)), cam.shape)
        win = seg[max(r - tolerance, 0): r + tolerance + 1, max(c - tolerance, 0): c + tolerance + 1]
        out.append(set(np.unique(win).tolist()))
    return out


def pointing_game(
    cams: np.ndarray, segs: np.ndarray, hits: Sequence[str] = POINTING_HITS, tolerance: int = 0
) -> dict[str, float]:
    """Share of maps whose peak lies on each category in `hits` and on any of them."""
    unknown = [h for h in hits if h not in CATEGORIES]
    if unknown:
        raise AnalysisError(f"unknown category {unknown[0]!r}; allowed: {', '.join(CATEGORIES)}")
    peaks = peak_categories(cams, segs, tolerance)
    ids = {h: CATEGORIES.index(h) for h in hits}
    out = {f"peak_on_{h}": float(np.mean([i in p for p in peaks])) for h, i in ids.items()}
    out["hit_rate"] = float(np.mean([bool(p & set(ids.values())) for p in peaks]))
    return out


# ----------------------------------------------------------------------------- aggregation
def bootstrap_mean(
    values: np.ndarray, groups: np.ndarray | None = None, n_boot: int = 1000,
    level: float = 0.95, seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column means of `values` (N, K) and percentile bootstrap intervals.

    With `groups` (one label per row, e.g. the episode) whole groups are resampled, since
    frames of one episode are not independent."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or not len(values):
        raise AnalysisError(f"bootstrap needs a non-empty (N, K) array, got {values.shape}")
    rng = np.random.default_rng(seed)
    labels = np.arange(len(values)) if groups is None else np.asarray(groups)
    uniq, inv = np.unique(labels, return_inverse=True)
    sums = np.zeros((len(uniq), values.shape[1]))
    np.add.at(sums, inv, values)
    counts = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
    draws = rng.integers(0, len(uniq), size=(n_boot, len(uniq)))
    boot = sums[draws].sum(1) / counts[draws].sum(1)[:, None]  # (n_boot, K)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(boot, [alpha, 1.0 - alpha], axis=0)
    return values.mean(0), lo, hi


@dataclass
class FrameRecord:
    """Per-frame measurements of one model: region shares and the peak's categories."""

    model: str
    episode: str
    frame: int
    masses: np.ndarray  # (K,) shares, NaN when the map was empty
    peak: set[int] = field(default_factory=set)


def measure_episode(
    models: dict[str, TapPolicy],
    episode: Episode,
    name: str,
    *,
    frames: Sequence[int] | None = None,
    config: AttentionConfig | None = None,
    kinds: dict[str, str] | None = None,
) -> tuple[list[FrameRecord], np.ndarray]:
    """Region shares of every model on the episode's frames; also the frames' segmentations."""
    if episode.seg is None:
        raise AnalysisError(f"episode {name} has no segmentation; region masses need seg labels")
    idx = list(range(episode.num_steps)) if frames is None else [int(f) for f in frames]
    segs = np.asarray(episode.seg)[idx]
    records: list[FrameRecord] = []
    for model_name, policy in models.items():
        kind = (kinds or {}).get(model_name)
        cams = attend(policy, episode, idx, kind=kind, config=config)
        masses = region_masses(cams, segs)
        peaks = peak_categories(cams, segs)
        records += [FrameRecord(model_name, name, f, m, p)
                    for f, m, p in zip(idx, masses, peaks, strict=True)]
    return records, segs


def measure_episodes(
    models: dict[str, TapPolicy],
    episodes: Iterable[tuple[str, Episode]],
    *,
    stride: int = 1,
    config: AttentionConfig | None = None,
    kinds: dict[str, str] | None = None,
    on_episode: Callable[[int], None] | None = None,
) -> tuple[list[FrameRecord], list[np.ndarray]]:
    """`measure_episode` over (name, episode) pairs, every `stride`-th frame of each; calls
    `on_episode(i)` after the i-th (1-based) episode, for a progress bar."""
    records: list[FrameRecord] = []
    segs: list[np.ndarray] = []
    for i, (name, episode) in enumerate(episodes, 1):
        rec, seg = measure_episode(models, episode, name, config=config, kinds=kinds,
                                   frames=range(0, episode.num_steps, stride))
        records += rec
        segs.append(seg)
        if on_episode is not None:
            on_episode(i)
    return records, segs


def summarize_masses(
    records: Sequence[FrameRecord], segs: np.ndarray | Sequence[np.ndarray],
    n_boot: int = 1000, seed: int = 0,
) -> pd.DataFrame:
    """One row per (model, category): mean share, bootstrap 95% interval (episodes resampled),
    the category's chance level (pixel share), the peak-hit rate and the frame count."""
    segs = np.concatenate([np.asarray(s).reshape(-1, *np.asarray(s).shape[-2:]) for s in segs])
    chance = chance_levels(segs)
    rows = []
    for model in dict.fromkeys(r.model for r in records):
        mine = [r for r in records if r.model == model and not np.isnan(r.masses).any()]
        if not mine:
            continue
        values = np.stack([r.masses for r in mine])
        mean, lo, hi = bootstrap_mean(values, np.array([r.episode for r in mine]), n_boot,
                                      seed=seed)
        for k, cat in enumerate(CATEGORIES):
            rows.append({
                "model": model, "category": cat, "share": mean[k], "lo": lo[k], "hi": hi[k],
                "chance": chance[cat], "peak_rate": float(np.mean([k in r.peak for r in mine])),
                "frames": len(mine),
            })
    return pd.DataFrame(rows, columns=["model", "category", "share", "lo", "hi", "chance",
                                       "peak_rate", "frames"])


def pointing_summary(
    records: Sequence[FrameRecord], hits: Sequence[str] = POINTING_HITS, n_boot: int = 1000,
    seed: int = 0,
) -> pd.DataFrame:
    """Pointing game per model over many frames: share of peaks on each of `hits` and on any
    of them, with bootstrap 95% intervals (episodes resampled)."""
    ids = [CATEGORIES.index(h) for h in hits]
    rows = []
    for model in dict.fromkeys(r.model for r in records):
        mine = [r for r in records if r.model == model]
        values = np.array([[float(i in r.peak) for i in ids] + [float(bool(r.peak & set(ids)))]
                           for r in mine])
        mean, lo, hi = bootstrap_mean(values, np.array([r.episode for r in mine]), n_boot,
                                      seed=seed)
        for k, name in enumerate([*(f"peak on {h}" for h in hits), "peak on " + " or ".join(hits)]):
            rows.append({"model": model, "measure": name, "rate": mean[k], "lo": lo[k],
                         "hi": hi[k], "frames": len(mine)})
    return pd.DataFrame(rows, columns=["model", "measure", "rate", "lo", "hi", "frames"])
