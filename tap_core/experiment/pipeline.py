"""The experiment end to end: every phase in order (each resumed where it stopped), then the
report (experiment.json) and the tables it prints."""

from __future__ import annotations

import json
import time
from dataclasses import asdict

import pandas as pd

from tap_core.evaluation.grounding import TABLE_FILE as GROUNDING_FILE
from tap_core.evaluation.grounding import (
    grounding_markdown,
    grounding_paired,
    grounding_rows,
    grounding_table,
    store_rows,
)
from tap_core.evaluation.tables import (
    format_tables,
    paired_tables,
    real_world_table,
    seed_summary,
    simpler_table,
)
from tap_core.experiment import cluster
from tap_core.experiment.config import Experiment
from tap_core.experiment.phases import (
    collect_demos,
    collect_other_tasks,
    collect_play_phase,
    evaluate_models,
    read_journal,
    run_phase,
    select_checkpoints,
    train_policies,
    train_stage1,
)
from tap_core.experiment.recipe import check_recipe
from tap_core.sim import SHARED_SCENE


def run_experiment(exp: Experiment) -> dict:
    """All phases; writes experiment.json with timings, data sizes and the tables. With
    several training seeds it also holds `train_seeds`, checkpoints keyed <run>@seed<N>,
    `seed_summary` (each arm's across-seed mean, hierarchical interval and per-seed values;
    also in seeds.csv) and `paired` (McNemar of TAP vs BC per seed and pooled; paired.csv).
    With --grounding it writes the grounding table of the shared-table test episodes
    (grounding.csv) and, with several seeds, adds their paired tests to paired.csv. With
    --ray every phase runs as Ray tasks on that cluster (cluster.session)."""
    with cluster.session(exp.ray, cluster.ships(exp.ray, exp.shared_dir)):
        return _run(exp)


def grounding_episodes(exp: Experiment, df: pd.DataFrame) -> pd.DataFrame:
    """grounding_rows of the test's shared-table episodes, their traces read where the run
    keeps them: beside a SQLite results.db, and with a PostgreSQL --store in the experiment's
    folder (its eval/, where evaluate_for puts them), which no server URL names."""
    if exp.store is None:
        return store_rows(exp.store_url("test"), df)
    return grounding_rows(df[df["task"].isin(SHARED_SCENE)], [exp.root])


def _run(exp: Experiment) -> dict:
    """run_experiment's phases and report, wherever their tasks run."""
    t0 = time.time()
    check_recipe(exp, record=True)
    report: dict = {"scale": exp.scale, "scale_config": asdict(exp.scale_config),
                    "seed": exp.seed, "workers": exp.workers, "data": {}}
    if exp.ray:
        report["cluster"] = {"address": exp.ray, **cluster.resources(exp.ray)}
    if exp.seeded:
        report["train_seeds"] = list(exp.train_seeds)
        report["shared_stage1"] = exp.shared_stage1
    report["policies"] = exp.policies
    report["data"]["play"] = run_phase(exp, "play", collect_play_phase)
    report["data"]["other_task"] = run_phase(exp, "other_tasks", collect_other_tasks)
    report["data"]["expert"] = run_phase(exp, "demos", collect_demos)
    paths = run_phase(exp, "stage1", train_stage1)
    paths |= run_phase(exp, "policies", train_policies)
    report["checkpoints"] = paths
    report["selected"] = run_phase(exp, "select", select_checkpoints)
    df = run_phase(exp, "test", evaluate_models, report["selected"])
    exp.timings["total_this_run"] = round(time.time() - t0, 1)
    journal = read_journal(exp)
    exp.timings["total"] = round(sum(e["seconds"] for e in journal.values()), 1)  # all runs
    report["timings_s"] = exp.timings
    report["split"] = "test"
    report["simpler_table"] = simpler_table(df).round(2).to_dict(orient="records")
    report["real_world_table"] = real_world_table(df).round(2).to_dict(orient="records")
    shared = grounding_episodes(exp, df) if exp.grounding else pd.DataFrame()
    grounding = grounding_table(shared) if len(shared) else None  # traces of shared-table tests
    if grounding is not None:
        grounding.to_csv(exp.root / GROUNDING_FILE, index=False)
    if exp.seeded:
        summary, paired = seed_summary(df), paired_tables(df)
        if grounding is not None:
            paired = pd.concat([paired, grounding_paired(shared)], ignore_index=True)
        summary.to_csv(exp.root / "seeds.csv", index=False)
        paired.to_csv(exp.root / "paired.csv", index=False)
        report["seed_summary"] = summary.round(2).to_dict(orient="records")
        report["paired"] = paired.to_dict(orient="records")
    (exp.root / "experiment.json").write_text(json.dumps(report, indent=1, default=str))
    print(format_tables(df))
    if grounding is not None:
        print("\nGrounding: the shared table, where only the instruction names the target\n\n"
              + grounding_markdown(grounding))
    print(f"[experiment] this run {exp.timings['total_this_run'] / 60:.1f} min; report in "
          f"{exp.root / 'experiment.json'}")
    return report
