"""Torch datasets over episodes on disk, streamed: larger than memory is fine.

.npy episodes are memory-mapped; compressed (.zst) ones decode chunk by chunk into one
LRU cache per dataset (`cache_mb`; by default as large as the decoded dataset, up to a quarter
of this machine's memory), so only recently used frames are held decoded. Sampling
stays uniform over transitions: a chunk decodes fast beside a training step (`tap bench
--only data`; docs/benchmarks.md), and since the store is lossless results do not depend on it.

`InverseDynamicsDataset` (Stage 1) yields (o_t, o_{t+1}, a_t) from every episode,
labelled or not; `BehaviorCloningDataset` (Stage 2 and Standard BC) yields
(o_t, instruction, a_t) from episodes that carry an instruction. Nothing is
dropped silently: every skipped episode is counted with its reason in `skipped`.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from tap_core.constants import CONTROL_HZ
from tap_core.data.episode import ChunkCache, list_episodes, read_episode, read_meta
from tap_core.errors import DataError


@dataclass
class SkipReport:
    """Episodes left out of a dataset, by reason."""

    reasons: Counter = field(default_factory=Counter)
    examples: dict[str, list[str]] = field(default_factory=dict)

    def add(self, reason: str, episode: Path) -> None:
        self.reasons[reason] += 1
        self.examples.setdefault(reason, [])
        if len(self.examples[reason]) < 3:
            self.examples[reason].append(episode.name)

    @property
    def total(self) -> int:
        return sum(self.reasons.values())

    def __str__(self) -> str:
        if not self.total:
            return "no episodes skipped"
        parts = [f"{n} {reason} (e.g. {', '.join(self.examples[reason])})"
                 for reason, n in self.reasons.items()]
        return f"skipped {self.total} episodes: " + "; ".join(parts)


def auto_cache_mb(metas: list[dict], share: float = 0.25) -> float:
    """MB of decoded-frame cache that holds every frame of these episodes, at most `share` of
    this machine's memory. Sampling is uniform over transitions, so a cache smaller than the
    dataset misses on most reads. For 5 robot-hours of play (about 5 GB decoded), Stage 1 ran at
    213 samples/s with a 1 GB cache and 231 once every frame was cached: decoding is a small
    share of a step."""
    need = sum((m["num_steps"] + 1) * int(np.prod(m["image_shape"])) for m in metas) / 2**20
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20
    return min(need * 1.05 + 16.0, share * total)


class EpisodeDataset(Dataset):
    """Shared indexing: one item per usable transition of the selected episodes."""

    needs_instruction = False

    def __init__(self, roots: list[str | Path] | str | Path, image_size: int | None = None,
                 control_hz: float | None = CONTROL_HZ, episodes: list[Path] | None = None,
                 cache_mb: float | None = None):
        roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
        self.skipped = SkipReport()
        self.episodes: list[Path] = []
        self.meta: list[dict] = []
        candidates = episodes if episodes is not None else [
            ep for root in roots for ep in list_episodes(root)
        ]
        for ep in candidates:
            reason = self._reject(read_meta(ep), image_size, control_hz)
            if reason:
                self.skipped.add(reason, ep)
            else:
                self.episodes.append(ep)
                self.meta.append(read_meta(ep))
        if not self.episodes:
            raise DataError(f"no usable episodes in {[str(r) for r in roots]}: {self.skipped}")
        lengths = np.array([m["num_steps"] for m in self.meta])
        self._starts = np.concatenate([[0], np.cumsum(lengths)])
        self._cache: dict[int, object] = {}  # episode objects (cheap: arrays are lazy)
        if cache_mb is None:
            cache_mb = auto_cache_mb(self.meta)
        self.frame_cache = ChunkCache(int(cache_mb * 2**20))  # decoded .zst chunks

    def _reject(self, meta: dict, image_size: int | None, control_hz: float | None) -> str:
        if meta.get("num_steps", 0) < 1:
            reason = "empty (no actions)"
        elif image_size and meta["image_shape"][:2] != [image_size, image_size]:
            reason = f"image size {meta['image_shape'][:2]} != {image_size}"
        elif control_hz and abs(meta["control_hz"] - control_hz) > 1e-6:
            reason = f"control rate {meta['control_hz']} Hz != {control_hz} Hz (downsample first)"
        elif self.needs_instruction and not meta.get("instruction", "").strip():
            reason = "no instruction (task-agnostic data; used by Stage 1 only)"
        else:
            reason = ""
        return reason

    def __len__(self) -> int:
        return int(self._starts[-1])

    def _locate(self, index: int) -> tuple[int, int]:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} transitions")
        ep = int(np.searchsorted(self._starts, index, side="right") - 1)
        return ep, index - int(self._starts[ep])

    def episode(self, i: int):
        if i not in self._cache:
            self._cache[i] = read_episode(self.episodes[i], cache=self.frame_cache)
        return self._cache[i]

    def actions(self) -> np.ndarray:
        """All actions (N, 7) of the dataset, for normalisation statistics."""
        return np.concatenate([np.asarray(self.episode(i).actions)
                               for i in range(len(self.episodes))])

    def instructions(self) -> list[str]:
        return sorted({m.get("instruction", "") for m in self.meta} - {""})

    def describe(self) -> str:
        sources = Counter(m.get("source") for m in self.meta)
        return (f"{len(self)} transitions from {len(self.episodes)} episodes "
                f"({dict(sources)}); {self.skipped}")


class InverseDynamicsDataset(EpisodeDataset):
    """(o_t, o_{t+1}, a_t) from every episode, with or without an instruction."""

    def __getitem__(self, index: int):
        ep, t = self._locate(index)
        episode = self.episode(ep)
        frames = torch.from_numpy(np.array(episode.frames[t : t + 2]))  # (2, H, W, 3) uint8
        return frames[0], frames[1], torch.from_numpy(np.array(episode.actions[t]))


class BehaviorCloningDataset(EpisodeDataset):
    """(o_t, instruction, a_t) from episodes that carry an instruction."""

    needs_instruction = True

    def __getitem__(self, index: int):
        ep, t = self._locate(index)
        episode = self.episode(ep)
        frame = torch.from_numpy(np.array(episode.frames[t]))  # (H, W, 3) uint8
        return frame, episode.instruction, torch.from_numpy(np.array(episode.actions[t]))


def split_episodes(episodes: list[Path], val_fraction: float, seed: int
                   ) -> tuple[list[Path], list[Path]]:
    """Hold out whole episodes (not transitions) for validation, reproducibly."""
    order = np.random.default_rng(seed).permutation(len(episodes))
    n_val = int(round(val_fraction * len(episodes)))
    if val_fraction > 0 and len(episodes) >= 2:
        n_val = min(max(1, n_val), len(episodes) - 1)
    val = sorted(episodes[i] for i in order[:n_val])
    train = sorted(episodes[i] for i in order[n_val:])
    return train, val
