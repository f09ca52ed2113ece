"""`tap experiment`: the TAP experiment end to end, from nothing.

Phases (PHASES), each skipping the work whose output exists, so an interrupted experiment
resumes where it stopped:

    play         random play (Algorithm 1) across every scene, resets, train visual pool
    other_tasks  task-irrelevant demos of OTHER_TASKS, failures kept, no instruction
    demos        expert demos of the target tasks, standard scene
    stage1       Stage 1 (inverse dynamics) on play + other-task demos
    policies     Stage 2 from Stage 1, and Standard BC from scratch, identical data and steps
    select       each policy's checkpoint chosen on `val` seeds (the same rule for both)
    test         the real-world protocol and the SIMPLER four on `test` seeds, selected
                 checkpoints only

`tap experiment --plan` measures this machine's rates on a few steps of each kind of work
and prints what every phase will cost (and what of it already exists) before anything runs.
`phases.json` in the output folder keeps each phase's state and seconds across runs.
`--train-seeds 0 1 2` trains every arm (Stage 1, Stage 2 from that seed's Stage 1, Standard BC)
once per training seed into runs/seed<N>/, selects each seed's checkpoints on val by the same
rule and evaluates every seed's policies on the same test seeds, stored as <model>@seed<N>;
the data phases are shared (their seed stays `--seed`). Without it, one training run with
`--seed`, in runs/<name>/ (the layout of the fixtures).
Comparisons after the phases (`--compare`): data_efficiency (TAP and BC with fewer demos per
task, each selected on val, tested on test) and azimuth (the selected policies over a
camera-azimuth grid on test seeds). `--export-fixtures` copies what the workbench pages need
into fixtures/, the comparisons' tables included.

`--ray ADDRESS --shared-dir PATH --store postgresql+psycopg://...` runs every phase as Ray
tasks on that cluster (docs/experiment.md, "On a cluster").

The modules, in the order they build on each other: config (scales, the Experiment, its
training runs), cluster (`--ray`: the Ray tasks, the PostgreSQL databases), phases (each
phase, the phase journal), recipe (recipe.json), planning (`--plan`), comparisons
(`--compare`), pipeline (the run end to end), export (`--export-fixtures`).
"""

from tap_core.experiment.comparisons import (
    AZIMUTH_SWEEP,
    STAGE1_SHARES,
    azimuth_curve,
    data_efficiency,
    demo_subset,
    stage1_scale,
    stage1_subset,
)
from tap_core.experiment.config import (
    PHASES,
    POLICY_MODELS,
    SCALES,
    TARGET_TASKS,
    Experiment,
    Scale,
)
from tap_core.experiment.export import (
    EXPORTED_COMPARISONS,
    FIXTURE_CHECKPOINTS,
    FIXTURE_MODELS,
    export_fixtures,
    export_results,
    seed_run,
)
from tap_core.experiment.pipeline import run_experiment
from tap_core.experiment.planning import PhaseCost, format_plan, measure_rates, plan
from tap_core.experiment.recipe import RECIPE_FILE, check_recipe

__all__ = [
    "AZIMUTH_SWEEP",
    "EXPORTED_COMPARISONS",
    "FIXTURE_CHECKPOINTS",
    "FIXTURE_MODELS",
    "PHASES",
    "POLICY_MODELS",
    "RECIPE_FILE",
    "SCALES",
    "STAGE1_SHARES",
    "TARGET_TASKS",
    "Experiment",
    "PhaseCost",
    "Scale",
    "azimuth_curve",
    "check_recipe",
    "data_efficiency",
    "demo_subset",
    "export_fixtures",
    "export_results",
    "format_plan",
    "measure_rates",
    "plan",
    "run_experiment",
    "seed_run",
    "stage1_scale",
    "stage1_subset",
]
