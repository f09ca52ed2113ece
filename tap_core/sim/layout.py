"""Object layouts on the table: non-overlapping (x, y, yaw) placements inside regions,
re-sampled until nothing collides (as dm_control's `initialize_episode` does)."""

from __future__ import annotations

import numpy as np

from tap_core.errors import SimError
from tap_core.sim.objects import ALL_OBJECTS

TABLE_REGION = (0.17, 0.42, -0.17, 0.17)  # x_lo, x_hi, y_lo, y_hi of free placement (m)
LAYOUT_MARGIN = 0.012  # m kept between object footprints
MAX_LAYOUT_TRIES = 2000

def sample_layout(rng: np.random.Generator, regions: dict[str, tuple[float, ...]],
                  fixed: dict[str, tuple[float, float]] | None = None,
                  valid=None) -> dict[str, tuple[float, float, float]]:
    """Sample (x, y, yaw) per object inside its region so that no footprints overlap.

    Objects are placed one after another (each re-sampled until it fits); when one cannot
    fit, the whole layout starts again. `fixed` objects are obstacles already placed (x, y);
    `valid(name, x, y)` may veto a position."""
    fixed = fixed or {}
    for _ in range(MAX_LAYOUT_TRIES // 20):
        layout: dict[str, tuple[float, float, float]] = {}
        for name, (x0, x1, y0, y1) in regions.items():
            r = ALL_OBJECTS[name].footprint
            for _ in range(50):
                x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
                yaw = rng.uniform(-np.pi, np.pi)
                clear = all(
                    np.hypot(x - ox, y - oy) >= r + ALL_OBJECTS[o].footprint + LAYOUT_MARGIN
                    for o, (ox, oy, *_rest) in {**fixed, **layout}.items())
                if clear and (valid is None or valid(name, x, y)):
                    layout[name] = (x, y, yaw)
                    break
            else:
                break
        if len(layout) == len(regions):
            return layout
    raise SimError(f"could not place {sorted(regions)} without overlap")
