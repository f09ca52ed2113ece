"""The comparisons after the phases (`tap experiment --compare`), each on one training run:
data_efficiency (TAP and BC with fewer demos per task), stage1_scale (TAP with Stage 1 on
shares of the task-agnostic episodes) and azimuth_curve (the selected policies over a
camera-azimuth grid); each subset of the data a dataset root of symlinks."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from tap_core.data.episode import list_episodes, read_meta
from tap_core.errors import ConfigError
from tap_core.evaluation.grids import parse_sweep
from tap_core.evaluation.protocol import REAL_WORLD_TASKS, SIMPLER_TASKS, EvalConfig
from tap_core.evaluation.tables import robustness_curve, simpler_table
from tap_core.experiment.config import POLICY_MODELS, Experiment
from tap_core.experiment.phases import evaluate_for, evaluate_real_world, select, train_all
from tap_core.store import read_results

STAGE1_SHARES = (0.4, 0.7)  # the paper's 8k and 14k of its 20k episodes; 1.0 is the default
AZIMUTH_SWEEP = "camera.azimuth=-30:30:5"  # held-out poses beyond the train pool's +-2.5 deg


def demo_subset(exp: Experiment, k: int) -> Path:
    """A dataset root of the first `k` demos (by name) of each real-world task and every demo
    of the other target tasks, as symlinks to the experiment's expert episodes."""
    root = exp.root / "data" / f"expert_{k}" / "episodes"
    root.mkdir(parents=True, exist_ok=True)
    kept: dict[str, int] = {}
    for ep in list_episodes(exp.root / "data" / "expert"):
        task = read_meta(ep)["task"]
        if task in REAL_WORLD_TASKS and kept.get(task, 0) >= k:
            continue
        kept[task] = kept.get(task, 0) + 1
        if not (root / ep.name).exists():
            (root / ep.name).symlink_to(ep.resolve(), target_is_directory=True)
    return root.parent


def data_efficiency(exp: Experiment, demos: tuple[int, ...] = (25, 50, 100)) -> pd.DataFrame:
    """TAP and Standard BC with `demos` per real-world task (the same step rule for both: steps
    in proportion to the demos, the default's steps at its demo count), each selected on val as
    the default is, then the real-world protocol on test. The default run is the last row (its
    demo count). Results in results-demos.db and data_efficiency.csv."""
    exp.single_seed("--compare data_efficiency")
    scale, plans = exp.scale_config, exp.trains()
    rows = []
    for k in demos:
        steps = max(scale.eval_every, round(scale.stage2_steps * k / scale.real_world_demos))
        runs = {}
        for run in POLICY_MODELS:
            cfg = replace(plans[run], data=[str(demo_subset(exp, k))], steps=steps,
                          out=str(exp.root / "runs" / f"{run}_demos{k}"))
            runs[f"{run}_demos{k}"] = cfg
        train_all(exp, runs, workers=exp.workers)
        chosen = select(exp, {run: Path(cfg.out) for run, cfg in runs.items()}, steps,
                        f"demos{k}")
        df = evaluate_real_world(exp, {f"{POLICY_MODELS[r]}_demos{k}": chosen[f"{r}_demos{k}"]
                                       for r in POLICY_MODELS}, "demos")
        rows.append(df.assign(demos=k, model=df["model"].str.removesuffix(f"_demos{k}")))
    rows.append(default_point(read_results(exp.store_url("test")), scale.real_world_demos))
    table = efficiency_table(pd.concat(rows))
    table.to_csv(exp.root / "data_efficiency.csv", index=False)
    return table


def default_point(results: pd.DataFrame, demos: int) -> pd.DataFrame:
    """The default run's real-world test rows of TAP and BC, as the curve's point at its own
    demo count (`results`: its test store, e.g. the fixtures' results.db)."""
    rows = results[results["task"].isin(REAL_WORLD_TASKS)
                   & results["model"].isin(POLICY_MODELS.values())]
    return rows.assign(demos=demos)


def efficiency_table(rows: pd.DataFrame) -> pd.DataFrame:
    """data_efficiency.csv: success mean and count per demos, model, task and scenario."""
    return rows.groupby(["demos", "model", "task", "scenario"], as_index=False)[
        "success"].agg(["mean", "count"])


def stage1_subset(exp: Experiment, share: float) -> Path:
    """A dataset root of `share` of the play and of the task-irrelevant episodes, as symlinks:
    each kind in one seeded order, its first round(share * n) kept, so a smaller share's
    episodes are all in every larger one."""
    if not 0.0 < share <= 1.0:
        raise ConfigError(f"a Stage 1 share must be in (0, 1], got {share}")
    root = exp.root / "data" / f"stage1_{round(100 * share)}" / "episodes"
    root.mkdir(parents=True, exist_ok=True)
    for kind in ("play", "other_task"):
        episodes = list_episodes(exp.root / "data" / kind)
        order = np.random.default_rng(exp.seed).permutation(len(episodes))
        for i in order[: round(share * len(episodes))]:
            if not (root / episodes[i].name).exists():
                (root / episodes[i].name).symlink_to(episodes[i].resolve(),
                                                     target_is_directory=True)
    return root.parent


def stage1_scale(exp: Experiment, shares: tuple[float, ...] = STAGE1_SHARES) -> pd.DataFrame:
    """TAP with Stage 1 on `shares` of the task-agnostic episodes (the paper's 8k / 14k / 20k
    analogue): for each, Stage 1 with the default's steps, Stage 2 from it with the default's
    steps, the checkpoint chosen on val, then the SIMPLER four on test. The default run is the
    share-1.0 row, and Standard BC's row shows where no Stage 1 lands. Rows in
    results-stage1.db, the table (the paper's layout, a row per share) in stage1_scale.csv."""
    exp.single_seed("--compare stage1_scale")
    scale, plans, runs = exp.scale_config, exp.trains(), exp.root / "runs"
    tags = {share: f"s{round(100 * share)}" for share in shares}
    stage1 = {f"stage1_{tag}": replace(plans["stage1"], data=[str(stage1_subset(exp, share))],
                                       out=str(runs / f"stage1_{tag}"))
              for share, tag in tags.items()}
    train_all(exp, stage1, workers=exp.workers)
    stage2 = {f"stage2_{tag}": replace(plans["stage2"], out=str(runs / f"stage2_{tag}"),
                                       init_from=str(runs / f"stage1_{tag}" / "final.safetensors"))
              for tag in tags.values()}
    train_all(exp, stage2, workers=exp.workers)
    chosen = select(exp, {run: Path(cfg.out) for run, cfg in stage2.items()},
                    scale.stage2_steps, "stage1")
    models = {f"tap_stage2_{tag}": chosen[f"stage2_{tag}"] for tag in tags.values()}
    df = evaluate_for(exp, EvalConfig(models=models, tasks=list(SIMPLER_TASKS),
                                      scenarios=["standard"], trials=scale.simpler_trials,
                                      workers=exp.workers, split="test",
                                      store_url=exp.store_url("stage1")))
    counts = [len(list_episodes(exp.root / "data" / k)) for k in ("play", "other_task")]
    default = read_results(exp.store_url("test"))
    default = default[default["task"].isin(SIMPLER_TASKS)
                      & default["model"].isin(POLICY_MODELS.values())]
    table = simpler_table(pd.concat([df, default]))
    share_of = {f"tap_stage2_{tag}": share for share, tag in tags.items()} | {
        POLICY_MODELS["stage2"]: 1.0, POLICY_MODELS["bc"]: 0.0}
    table.insert(1, "stage1_share", table["model"].map(share_of))
    table.insert(2, "stage1_episodes", [sum(round(v * n) for n in counts)
                                        for v in table["stage1_share"]])
    table = table.sort_values("stage1_share").reset_index(drop=True)
    table.to_csv(exp.root / "stage1_scale.csv", index=False)
    return table


def azimuth_curve(exp: Experiment, sweep: str = AZIMUTH_SWEEP, trials: int = 4) -> pd.DataFrame:
    """The selected policies over a camera-azimuth grid on the real-world tasks, test seeds.
    Rows in results-azimuth.db, the curve (success % with Wilson bounds per point) in
    azimuth_curve.csv."""
    exp.single_seed("--compare azimuth")
    models = {name: str(Path(exp.trains()[run].out) / "selected.safetensors")
              for run, name in POLICY_MODELS.items()}
    df = evaluate_real_world(exp, models, "azimuth", overrides=parse_sweep(sweep),
                             trials=trials)
    curve = robustness_curve(df)
    curve.to_csv(exp.root / "azimuth_curve.csv", index=False)
    return curve
