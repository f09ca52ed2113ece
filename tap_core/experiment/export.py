"""`tap experiment --export-fixtures`: what the workbench pages need, copied from a run folder
into fixtures/ (checkpoints, the results store with its videos and traces, sample episodes,
the report and the comparisons' tables); an experiment of several training seeds exports its
seed tables alone, or pools them into a run exported before."""

from __future__ import annotations

import json
import shutil
import sqlite3
import tempfile
from pathlib import Path

import pandas as pd
import sqlalchemy as sa

from tap_core import checkpoint
from tap_core.data.episode import list_episodes, read_meta
from tap_core.errors import AnalysisError, ConfigError
from tap_core.evaluation.grounding import TABLE_FILE as GROUNDING_FILE
from tap_core.evaluation.protocol import EXPERT, REAL_WORLD_TASKS
from tap_core.evaluation.tables import (
    EPISODE_COLUMNS,
    SEED_EPISODES,
    SEED_RUN,
    SEED_RUNS_DIR,
    SEED_TABLES,
)
from tap_core.experiment.config import TARGET_TASKS, Experiment, unseeded_name
from tap_core.scaling import pooling, seed_files
from tap_core.store import LabelStore, read_results
from tap_core.store.schema import episodes_table, labels_table, meta_table

FIXTURE_CHECKPOINTS = {"stage1": "final", "stage2": "selected", "bc": "selected"}
# runs/<name>/<which> -> checkpoints/<name>: the policies as `select` chose them on val


FIXTURE_MODELS = {"tap_stage2": "checkpoints/stage2.safetensors",
                  "standard_bc": "checkpoints/bc.safetensors"}


# run file -> fixtures file: the comparison tables the Scaling and Perturbation pages read
# (sweep/ is where the README's `tap sweep` command writes its grid)
EXPORTED_COMPARISONS = {"data_efficiency.csv": "comparisons/data_efficiency.csv",
                        "azimuth_curve.csv": "comparisons/azimuth_curve.csv",
                        "stage1_scale.csv": "comparisons/stage1_scale.csv",
                        "sweep/sweep.csv": "sweeps/sim_sweep.csv",
                        "sweep/sweep.json": "sweeps/sim_sweep.json"}


def seed_run(exp: Experiment) -> dict:
    """What the exported seed tables were measured on: the scale's demos and steps, the
    training seeds, the arms, whether one Stage 1 was shared, whether the demos held the
    shared table's (--grounding), its until_r2 rule (None: a fixed
    step count), the steps each Stage 1 trained (its final checkpoint's), the Stage 1
    weights' digests (one with --shared-stage1) and the data's seed and p_object (what
    `pooling.pool_runs` checks beside the recipe)."""
    scale = exp.scale_config
    stage1 = [Path(c.out) / "final.safetensors" for n, c in exp.seeded_trains().items()
              if unseeded_name(n) == "stage1"]
    return {"scale": exp.scale, "data_seed": exp.seed, "p_object": scale.p_object,
            "real_world_demos": scale.real_world_demos,
            "simpler_demos": scale.simpler_demos, "stage1_steps": scale.stage1_steps,
            "stage2_steps": scale.stage2_steps, "train_seeds": list(exp.train_seeds),
            "shared_stage1": exp.shared_stage1, "arms": list(exp.policies.values()),
            "grounding": exp.grounding,
            "stage1_until_r2": scale.stage1.get("until_r2"),
            "stage1_trained_steps": [int(checkpoint.read_sidecar(p)["provenance"]["step"])
                                     for p in stage1],
            "stage1_sha256": sorted({checkpoint.read_sidecar(p)["weights_sha256"]
                                     for p in stage1})}


def seed_episodes(exp: Experiment) -> pd.DataFrame:
    """The outcome of every test episode the seed tables count (EPISODE_COLUMNS): each
    training seed's arms and the expert, on the real-world tasks and the SIMPLER four."""
    names = set(exp.seeded_arms()) | {EXPERT}
    df = read_results(exp.store_url("test"))
    df = df[(df["split"] == "test") & df["model"].isin(names)
            & df["task"].isin(TARGET_TASKS)]
    return df[list(EPISODE_COLUMNS)].sort_values(["model", "task", "scenario", "seed"])


def _write_seed_tables(exp: Experiment, folder: Path) -> list[str]:
    """What a seeded export holds, written into `folder`: the seed tables, grounding.csv where
    this run made one with --grounding (not a table an earlier run left), every test
    episode's outcome (`seed_episodes`: what pooling reads) and seeds.json. Returns the
    tables' names."""
    folder.mkdir(parents=True, exist_ok=True)
    copied = list(SEED_TABLES)
    if exp.grounding and (exp.root / GROUNDING_FILE).is_file():
        copied.append(GROUNDING_FILE)
    for name in copied:
        shutil.copy2(exp.root / name, folder / name)
    seed_episodes(exp).to_csv(folder / SEED_EPISODES, index=False)
    (folder / SEED_RUN).write_text(json.dumps(seed_run(exp), indent=1))
    return [*copied, SEED_EPISODES]


def _export_pooled(exp: Experiment, runs: Path, pool_with: str) -> None:
    """The seed tables of `exp` pooled into the exported run runs/`pool_with`."""
    if not seed_files.PART_NAME.fullmatch(pool_with):  # a folder of `runs`, never a path out of it
        raise ConfigError(f"--pool-with {pool_with!r}: no exported seed run of that name in "
                          f"{runs}")
    with tempfile.TemporaryDirectory() as tmp:
        part = Path(tmp) / exp.root.name
        _write_seed_tables(exp, part)
        try:
            pooled = pooling.add_part(runs / pool_with, part)
        except AnalysisError as err:
            raise ConfigError(f"--pool-with {pool_with}: {err}") from err
    print(f"[experiment] the seed tables of {exp.root.name} pooled into {runs / pool_with}: "
          f"training seeds {', '.join(map(str, pooled['train_seeds']))} "
          f"({seed_files.POOL_NOTE})")


def copy_store(url: str, db: Path) -> None:
    """A SQLite file `db` holding every row of the results store at `url` (a PostgreSQL
    --store): the store's schema, then its meta, episode and label rows as they are."""
    db.unlink(missing_ok=True)
    LabelStore(f"sqlite:///{db}").close()  # the schema, at this code's version
    src, dst = sa.create_engine(url), sa.create_engine(f"sqlite:///{db}")
    try:
        with src.connect() as conn, dst.begin() as out:
            out.execute(meta_table.delete())
            for table in (meta_table, episodes_table, labels_table):
                rows = [dict(r._mapping) for r in conn.execute(sa.select(table))]
                if rows:
                    out.execute(table.insert(), rows)
    finally:
        src.dispose()
        dst.dispose()


def export_results(root: Path, dest: Path, store_url: str | None = None) -> None:
    """The results store (checkpoint paths made relative to `dest`, journal mode DELETE so a
    reader creates no -wal file) and its videos and traces, from a run folder into `dest`:
    the run's results.db, or with `store_url` (a PostgreSQL --store) that server's rows
    copied into a results.db (`copy_store`), the media from the run folder as before."""
    db = dest / "results.db"
    if store_url is not None:
        copy_store(store_url, db)
    else:
        src = sqlite3.connect(root / "results.db")
        db.unlink(missing_ok=True)
        src.execute("VACUUM INTO ?", (str(db),))
        src.close()
    con = sqlite3.connect(db)
    for model, path in FIXTURE_MODELS.items():
        con.execute("UPDATE episodes SET checkpoint = ? WHERE model = ?", (path, model))
    con.commit()
    con.execute("PRAGMA journal_mode=DELETE")
    files = [f for row in con.execute("SELECT video, trace FROM episodes") for f in row if f]
    con.close()
    shutil.rmtree(dest / "eval", ignore_errors=True)
    for rel in files:  # only the stored rows' videos and traces (not val's or the sweeps')
        for src_file in (root / rel).parent.glob(f"{Path(rel).stem}.*"):  # .npz with its .json
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src_file, (dest / rel).parent / src_file.name)


def _export_samples(exp: Experiment, samples: Path, episodes_per_source: int) -> list[str]:
    """`episodes_per_source` episodes of each data source (expert demos per real-world task)
    into the dataset root `samples`; returns the sources."""
    shutil.rmtree(samples, ignore_errors=True)
    picked: dict[str, int] = {}
    for ep in list_episodes(exp.root / "data"):
        meta = read_meta(ep)
        key = meta["source"] if meta["source"] != "expert" else f"expert/{meta['task']}"
        if key.startswith("expert/") and meta["task"] not in REAL_WORLD_TASKS:
            continue
        if picked.get(key, 0) < episodes_per_source:
            picked[key] = picked.get(key, 0) + 1
            shutil.copytree(ep, samples / "episodes" / ep.name)
    return sorted(picked)


def export_fixtures(exp: Experiment, dest: Path, episodes_per_source: int = 1,
                    pool_with: str | None = None) -> None:
    """Copy checkpoints, the results store with its videos and traces, a few episodes of
    each data source and the report into `dest` (what the pages show out of the box). The
    fixtures hold one training run: an experiment of several training seeds exports its seed
    tables (seeds.csv, paired.csv, grounding.csv where --grounding made one, with seeds.json:
    the run) into `dest`/comparisons/seeds/<run folder's name>/ and nothing else; with
    `pool_with` (the name of a run exported there before, of the same recipe with other
    training seeds) they are pooled into that run's folder instead (`pooling.add_part`)."""
    if exp.seeded:
        missing = [f for f in SEED_TABLES if not (exp.root / f).is_file()]
        if missing:
            raise ConfigError(f"{exp.root} has no {', '.join(missing)} yet: run its test phase")
        runs = dest / "comparisons" / SEED_RUNS_DIR
        if pool_with is not None:
            return _export_pooled(exp, runs, pool_with)
        copied = _write_seed_tables(exp, runs / exp.root.name)
        print(f"[experiment] {', '.join(copied)} of {len(exp.train_seeds)} training "
              f"seeds exported to {runs / exp.root.name} (the Scaling page lists every run "
              "there)")
        return
    dest.mkdir(parents=True, exist_ok=True)
    for name, which in FIXTURE_CHECKPOINTS.items():
        weights, sidecar = checkpoint.paths(exp.root / "runs" / name / which)
        (dest / "checkpoints").mkdir(exist_ok=True)
        shutil.copy2(weights, dest / "checkpoints" / f"{name}.safetensors")
        shutil.copy2(sidecar, dest / "checkpoints" / f"{name}.json")
    export_results(exp.root, dest, exp.store_url("test") if exp.store is not None else None)
    sources = _export_samples(exp, dest / "datasets" / "samples", episodes_per_source)
    shutil.copy2(exp.root / "experiment.json", dest / "experiment.json")
    for src, rel in EXPORTED_COMPARISONS.items():  # the comparisons that were run
        if (exp.root / src).is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(exp.root / src, dest / rel)
    print(f"[experiment] fixtures exported to {dest}: {sources}")
