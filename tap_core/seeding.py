"""The one way seeds are derived from a run's seed and a position (episode, session, step).

Every stream of randomness (play sessions, expert attempts, training batches, augmentation)
takes its seed from the run's seed and where it is, never from the order things happen to run
in, so a resumed or parallel run draws exactly what an uninterrupted serial run draws.
"""

from __future__ import annotations

import numpy as np


def derive_seed(*parts: int) -> int:
    """A 31-bit seed from integers (stable across runs, processes and platforms)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0] >> 1)


def rng(*parts: int) -> np.random.Generator:
    """A generator seeded by `parts` (the run's seed first, then the position)."""
    return np.random.default_rng([int(p) for p in parts])


def torch_step_seed(seed: int, step: int, rank: int | None = None) -> int:
    """Seed of a training step's torch draws: the global one (dropout, shared by all ranks)
    without `rank`, a rank's own (augmentation) with it."""
    base = seed * 1_000_003 + step
    return base if rank is None else base + step * 6 + rank
