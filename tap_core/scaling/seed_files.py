"""The files of a training-seed run (`tap experiment --train-seeds ...`), read as untrusted:
seeds.csv (`tables.seed_summary`: each arm's across-seed mean, its hierarchical 95% interval and
every seed's own value, `per_seed` a JSON object of seed -> percent) and seeds.json (the run it
was measured on), where a workspace keeps them (`find_runs`), and the run in words."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pandas as pd

from tap_core.errors import AnalysisError
from tap_core.evaluation.grounding import TABLE_FILE as GROUNDING_TABLE
from tap_core.evaluation.tables import (
    SEED_COLUMNS,
    SEED_EPISODES,
    SEED_RUN,
    SEED_RUNS_DIR,
    SEED_TABLES,
    checked_csv,
)
from tap_core.jsontypes import is_int, is_number
from tap_core.scaling.arms import ARMS

FILE, PAIRED_FILE = SEED_TABLES
RUN_FILE = SEED_RUN  # beside seeds.csv: the run it was measured on (experiment.seed_run)
RUNS_DIR = SEED_RUNS_DIR  # comparisons/seeds/<run>/: one folder per exported run
EPISODES_FILE = SEED_EPISODES  # every test episode's outcome, where the export holds it
GROUNDING_FILE = GROUNDING_TABLE  # beside seeds.csv where the run had --grounding
RUN_INTS = ("real_world_demos", "simpler_demos", "stage1_steps", "stage2_steps")
DATA = ("scale", "data_seed", "p_object")  # the run's data, where recorded (null: older export)
SHA256 = re.compile(r"[0-9a-f]{64}")
PART_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")  # a run folder's name
POOL_NOTE = ("SIMPLER Avg-All is not pooled: it needs each episode's partial success, which "
             "a part exported before episodes.csv does not hold")


def read_seeds(source: Path | str | bytes, name: str = "training seeds") -> pd.DataFrame:
    """seeds.csv (a path or its bytes), checked: its columns, numbers, seeds >= 1, percentages
    in [0, 100] with ci_low <= mean <= ci_high, and per_seed a JSON object of numbers."""
    df = checked_csv(source, SEED_COLUMNS, ("seeds", "mean", "ci_low", "ci_high", "trials"), name)
    if (df["seeds"] < 1).any() or (df["trials"] < 1).any():
        raise AnalysisError(f"{name}: seeds and trials must be >= 1 in every row")
    pct = df[["mean", "ci_low", "ci_high"]]
    if not (pct.ge(0) & pct.le(100)).all().all() or (df["ci_low"] > df["mean"] + 1e-9).any() \
            or (df["mean"] > df["ci_high"] + 1e-9).any():
        raise AnalysisError(f"{name}: mean, ci_low and ci_high are percentages with "
                            "ci_low <= mean <= ci_high")
    return df.assign(per_seed=[json.dumps(per_seed(v, name)) for v in df["per_seed"]])


def per_seed(text, name: str = "training seeds") -> dict[str, float]:
    """A row's per_seed JSON as {seed: percent}; AnalysisError unless it is one."""
    try:
        values = json.loads(str(text))
    except ValueError as err:
        raise AnalysisError(f"{name}: per_seed {str(text)[:40]!r} is not JSON") from err
    if not isinstance(values, dict) or not all(
            is_number(v) and 0 <= v <= 100
            for v in values.values()):
        raise AnalysisError(f"{name}: per_seed must map each seed to a percentage")
    return {str(k): float(v) for k, v in values.items()}


def find_runs(comparisons: Path) -> list[Path]:
    """The folders of a workspace's comparisons/ that hold a seeds.csv: comparisons/seeds/<run>/
    of each exported run (by name; a folder that resolves outside comparisons/ is skipped), then
    comparisons/ itself where an older export put seeds.csv there."""
    base = Path(comparisons)
    top = base.resolve()
    runs = sorted(p for p in (base / RUNS_DIR).glob("*") if p.is_dir()
                  and p.resolve().is_relative_to(top) and (p / FILE).is_file())
    return runs + ([base] if (base / FILE).is_file() else [])


def read_run(path: Path, name: str = RUN_FILE) -> dict:
    """A seeds.json (an untrusted file), checked: RUN_INTS as non-negative integers,
    train_seeds a list of integers, shared_stage1 a boolean, stage1_until_r2 null or in (0, 1)
    and stage1_trained_steps step counts, grounding a boolean, stage1_sha256 a list of the
    Stage 1 weights' digests, pooled_from (a pooled run's parts: folder name -> training
    seeds) and DATA (these absent from older exports); arms kept only where known."""
    try:
        run = json.loads(Path(path).read_text()[:10_000])
    except (OSError, ValueError) as err:
        raise AnalysisError(f"{name}: not readable as JSON ({err})") from err
    ok = (isinstance(run, dict) and all(_count(run.get(k)) for k in RUN_INTS)
          and isinstance(run.get("shared_stage1"), bool)
          and isinstance(run.get("train_seeds"), list)
          and all(is_int(t) for t in run["train_seeds"]))
    if not ok:
        raise AnalysisError(f"{name}: needs {', '.join(RUN_INTS)} (integers), train_seeds "
                            "(a list of integers) and shared_stage1 (true / false)")
    arms = [a for a in run.get("arms", []) if a in ARMS] if isinstance(
        run.get("arms"), list) else []
    r2, trained = run.get("stage1_until_r2"), run.get("stage1_trained_steps", [])
    if not (r2 is None or isinstance(r2, float) and 0 < r2 < 1) or not (
            isinstance(trained, list) and all(_count(t) for t in trained)):
        raise AnalysisError(f"{name}: stage1_until_r2 must be null or a number in (0, 1) and "
                            "stage1_trained_steps a list of step counts")
    grounding = run.get("grounding", False)
    if not isinstance(grounding, bool):
        raise AnalysisError(f"{name}: grounding must be true or false")
    sha = run.get("stage1_sha256", [])
    if not (isinstance(sha, list) and all(isinstance(h, str) and SHA256.fullmatch(h)
                                          for h in sha)):
        raise AnalysisError(f"{name}: stage1_sha256 must be a list of SHA-256 hex digests")
    data = {k: run.get(k) for k in DATA}
    if not ((data["scale"] is None or isinstance(data["scale"], str)
             and PART_NAME.fullmatch(data["scale"]))
            and (data["data_seed"] is None or is_int(data["data_seed"]))
            and (data["p_object"] is None or is_number(data["p_object"])
                 and 0 <= data["p_object"] <= 1)):
        raise AnalysisError(f"{name}: scale must be a name, data_seed an integer and p_object "
                            "a number in [0, 1]")
    pooled = run.get("pooled_from", {})
    if not (isinstance(pooled, dict) and all(
            isinstance(k, str) and PART_NAME.fullmatch(k) and isinstance(v, list)
            and all(is_int(t) for t in v) for k, v in pooled.items())):
        raise AnalysisError(f"{name}: pooled_from must map each part's folder name to its "
                            "training seeds")
    return {**{k: run[k] for k in RUN_INTS}, "train_seeds": run["train_seeds"],
            "shared_stage1": run["shared_stage1"], "arms": arms, "stage1_until_r2": r2,
            "stage1_trained_steps": trained, "grounding": grounding, "stage1_sha256": sha,
            "pooled_from": pooled, **data}


def _count(value) -> bool:
    """Whether a JSON value is a non-negative integer."""
    return is_int(value) and value >= 0


def stage1_recipe(run: dict) -> str:
    """A run's Stage 1 in words (a `read_run` dict): its step count, or the R² rule with its
    bound and where each Stage 1 stopped."""
    if run["stage1_until_r2"] is None:
        return f"{run['stage1_steps']:,} Stage 1 steps"
    stopped = ", ".join(f"{t:,}" for t in run["stage1_trained_steps"])
    return (f"Stage 1 until its validation dx, dy, dz R² reached {run['stage1_until_r2']:g} "
            f"(at most {run['stage1_steps']:,} steps" + (f"; stopped at {stopped}" if stopped
                                                         else "") + ")")


def describe_run(path: Path, name: str = RUN_FILE) -> str:
    """One sentence on the run seeds.csv comes from, from its seeds.json (`read_run`: only
    numbers, booleans and known names are repeated)."""
    run = read_run(path, name)
    stage1 = ("a Stage 1 per seed" if not run["shared_stage1"] else
              "one Stage 1 per pooled part, shared by its seeds: one recipe on one data seed"
              if run["pooled_from"] else "one Stage 1 shared by every seed")
    return (f"Measured on {run['real_world_demos']} demos per real-world task "
            f"({run['simpler_demos']} per other SIMPLER task"
            + (" and per shared-table task" if run["grounding"] else "")
            + f"), {run['stage2_steps']:,} Stage 2 "
            f"/ BC steps and {stage1_recipe(run)} ({stage1}); training seeds "
            f"{', '.join(map(str, run['train_seeds']))}"
            + (f"; arms: {', '.join(ARMS[a] for a in run['arms'])}" if run["arms"] else "")
            + (f"; pooled from the exported runs {_parts_text(run['pooled_from'])}"
               + ("" if (Path(path).parent / EPISODES_FILE).is_file() else f" ({POOL_NOTE})")
               if run["pooled_from"] else "") + ".")


def _parts_text(pooled: dict[str, list[int]]) -> str:
    return ", ".join(f"{name} (seeds {', '.join(map(str, seeds))})"
                     for name, seeds in pooled.items())


def run_label(folder: Path) -> str:
    """How a run folder is named on the page: its seeds.json's demo count, else its name."""
    try:
        return f"{read_run(folder / RUN_FILE)['real_world_demos']} demos ({folder.name})"
    except AnalysisError:
        return folder.name
