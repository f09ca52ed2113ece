"""Rewrite the default run's point (its demo count) of fixtures/comparisons/data_efficiency.csv
from fixtures/results.db, the store the README and the Scaling page read: the point is the
default run itself, so it must be that store's test rows (its 6 re-evaluated episodes included).

    .venv/bin/python scripts/refresh_default_point.py
"""

from __future__ import annotations

import pandas as pd

from tap_core.evaluation.tables.splits import select_split
from tap_core.experiment import SCALES
from tap_core.experiment.comparisons import default_point, efficiency_table
from tap_core.store import read_results
from tap_core.workspace import FIXTURES

CSV = FIXTURES / "comparisons" / "data_efficiency.csv"

if __name__ == "__main__":
    demos = SCALES["default"].real_world_demos
    table = pd.read_csv(CSV)
    store = select_split(read_results(f"sqlite:///{FIXTURES / 'results.db'}"), "test")
    point = efficiency_table(default_point(store, demos))
    out = pd.concat([table[table["demos"] != demos], point]).reset_index(drop=True)
    out.to_csv(CSV, index=False)
    print(f"{CSV}: the {demos}-demo point rewritten from the fixtures' store ({len(point)} rows)")
