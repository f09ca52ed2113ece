"""Success tables from stored rows: Wilson intervals, the paper's SIMPLER and real-world layouts,
robustness curves, and the Markdown `tap report` prints beside the paper's numbers.

Tables never pool seed splits silently: each builder takes `split` ("test", "val", "unsplit"
or "all", which pools them on purpose) and refuses rows of several splits without one.

Training seeds: `tap experiment --train-seeds 0 1 2` stores each seed's policies as
`<model>@seed<N>` (`seeded_name`). Where rows carry several training seeds the Markdown tables
show each arm's across-seed mean with the hierarchical interval (seeds, then trials) and the
per-seed values beside it, plus McNemar's paired test of TAP vs BC (`seed_summary`,
`paired_table`); rows without a seed tag read as before.

One idea per module: `splits` (seed splits), `success` (success tables), `train_seeds`
(tables over training seeds), `curves` (robustness curves and their figure), `paper` (ours
beside the paper's), `suggestions` (the automatic failure suggestions), `report` (the README
block).
"""

# moved to the modules below; imported here for callers
from tap_core.evaluation.protocol import EXPERT
from tap_core.evaluation.tables.curves import (
    checked_csv,
    curve_figure,
    read_curve,
    robustness_curve,
)
from tap_core.evaluation.tables.success import (
    format_tables,
    partial_table,
    real_world_table,
    scenario_table,
    simpler_table,
    wilson,
)
from tap_core.evaluation.tables.train_seeds import (
    ARM_PAIRS,
    BC,
    EPISODE_COLUMNS,
    PAIRED_COLUMNS,
    PHI_ONLY,
    SEED_COLUMNS,
    SEED_EPISODES,
    SEED_RUN,
    SEED_RUNS_DIR,
    SEED_TABLES,
    SEED_TAG,
    TAP,
    UNTAGGED,
    paired_markdown,
    paired_rows,
    paired_tables,
    seed_summary,
    seeded_name,
    with_train_seeds,
)

__all__ = [
    "ARM_PAIRS", "BC", "EPISODE_COLUMNS", "EXPERT", "PAIRED_COLUMNS", "PHI_ONLY", "SEED_COLUMNS",
    "SEED_EPISODES", "SEED_RUN", "SEED_RUNS_DIR", "SEED_TABLES", "SEED_TAG", "TAP", "UNTAGGED",
    "checked_csv", "curve_figure", "format_tables", "paired_markdown", "paired_rows",
    "paired_tables", "partial_table", "read_curve", "real_world_table", "robustness_curve",
    "scenario_table", "seed_summary", "seeded_name", "simpler_table", "wilson",
    "with_train_seeds",
]
