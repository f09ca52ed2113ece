"""Pooling exported seed runs of one recipe with disjoint training seeds into one run: every
part's test episodes (its episodes.csv, or what its seeds.csv's cells stand for) recomputed as
one seed table, and every part's per-seed McNemar beside the pooled test."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pandas as pd

from tap_core.errors import AnalysisError
from tap_core.evaluation.protocol import EXPERT
from tap_core.evaluation.stats import McNemar, PairedTest, mcnemar_counts
from tap_core.evaluation.tables import (
    EPISODE_COLUMNS,
    PAIRED_COLUMNS,
    SEED_TABLES,
    SEED_TAG,
    UNTAGGED,
    checked_csv,
    paired_rows,
    seed_summary,
    seeded_name,
)
from tap_core.scaling.seed_files import (
    DATA,
    EPISODES_FILE,
    FILE,
    GROUNDING_FILE,
    PAIRED_FILE,
    RUN_FILE,
    RUN_INTS,
    per_seed,
    read_run,
    read_seeds,
)

PARTS_DIR = "parts"  # a pooled run's folder keeps each exported part in parts/<name>/
RECIPE = (*RUN_INTS, "shared_stage1", "stage1_until_r2", "arms")  # what pooled runs share
POOLED_METRICS = ("real_world", "real_world_average", "simpler_entire")
MAX_TRIALS = 100_000  # per cell and seed: what a table to pool may claim
MAX_EPISODES_BYTES = 50_000_000  # what an episodes.csv to pool may weigh


def read_paired(source: Path | str | bytes, name: str = "paired.csv") -> pd.DataFrame:
    """paired.csv (`tables.paired_tables`; an untrusted file), checked: its columns, counts
    that are whole numbers >= 0 with a_only + b_only <= pairs, p-values in [0, 1]."""
    df = checked_csv(source, PAIRED_COLUMNS, ("pairs", "a_only", "b_only", "pvalue"), name)
    counts = df[["pairs", "a_only", "b_only"]]
    seeds = df["train_seed"].astype(str)
    if not ((counts >= 0) & (counts % 1 == 0)).all().all() or (
            df["a_only"] + df["b_only"] > df["pairs"]).any() or not df["pvalue"].between(
            0, 1).all() or not (seeds.str.fullmatch(r"\d{1,9}") | (seeds == "pooled")).all():
        raise AnalysisError(f"{name}: pairs, a_only and b_only must be counts with a_only + "
                            "b_only <= pairs, pvalue in [0, 1] and train_seed a seed or "
                            "'pooled'")
    return df.assign(train_seed=seeds)


def _episodes(df: pd.DataFrame, name: str) -> pd.DataFrame:
    """The test outcomes a seeds.csv's per-cell rows (real_world, simpler_entire) stand for:
    per cell and training seed, as many successes as its percentage of its trials (every seed
    ran the same trials; a SIMPLER task's standard scene that is a real-world task's cell too
    counted once). AnalysisError where a percentage is not a count of those trials."""
    out, cells = [], set()
    for r in df[df["metric"].isin(["real_world", "simpler_entire"])].to_dict(orient="records"):
        cell = (r["task"], r["scenario"], r["model"])
        if cell in cells:
            continue
        cells.add(cell)
        n = r["trials"] / r["seeds"]
        if not float(n).is_integer() or n > MAX_TRIALS:
            raise AnalysisError(f"{name}: {r['model']} on {r['task']} / {r['scenario']} has "
                                f"{r['trials']} trials over {r['seeds']} seeds, not as many "
                                f"per seed (at most {MAX_TRIALS:,})")
        for seed, pct in per_seed(r["per_seed"], name).items():
            if seed != UNTAGGED and not re.fullmatch(r"\d{1,9}", seed):
                raise AnalysisError(f"{name}: per_seed names seed {seed[:20]!r}, not a number")
            k = pct * n / 100
            if abs(k - round(k)) > 0.01:
                raise AnalysisError(f"{name}: {pct}% of {int(n)} trials ({r['model']}, seed "
                                    f"{seed}) is not a count of successes")
            model = r["model"] if seed == UNTAGGED else seeded_name(r["model"], int(seed))
            out += [{"task": r["task"], "scenario": r["scenario"], "model": model, "trial": i,
                     "success": i < round(k), "split": "test"} for i in range(int(n))]
    return pd.DataFrame(out)


def read_episodes(path: Path, table: pd.DataFrame, name: str = EPISODES_FILE) -> pd.DataFrame:
    """An exported run's episodes.csv (an untrusted file), checked: EPISODE_COLUMNS, at most
    MAX_EPISODES_BYTES, seeds that are numbers, success and partial true / false, each model a
    training seed's arm or the expert, and the same count of trials and of successes in every
    cell as `table` (the run's seeds.csv) holds. Returns its rows as test rows."""
    if Path(path).stat().st_size > MAX_EPISODES_BYTES:
        raise AnalysisError(f"{name}: larger than {MAX_EPISODES_BYTES:,} bytes")
    df = checked_csv(path, EPISODE_COLUMNS, ("seed",), name)
    models = df["model"].astype(str)
    if not (df["success"].dtype == bool and df["partial"].dtype == bool):
        raise AnalysisError(f"{name}: success and partial must be True or False in every row")
    if not (models.str.fullmatch(SEED_TAG.pattern) | (models == EXPERT)).all():
        raise AnalysisError(f"{name}: every model must be <arm>@seed<N> or {EXPERT}")
    cell = ["task", "scenario", "model"]
    counts = _episodes(table, name).groupby(cell)["success"].agg(["size", "sum"])
    held = df.groupby(cell)["success"].agg(["size", "sum"])
    if not held.index.isin(counts.index).all() or not held.reindex(counts.index).fillna(
            -1).astype(int).equals(counts.astype(int)):
        raise AnalysisError(f"{name}: its cells, trials or successes differ from the run's "
                            f"{FILE}")
    df = df.assign(split="test")
    avg = table[table["metric"] == "simpler_avg_all"]
    if len(avg):  # the partial successes, against the run's own Avg-All per seed
        mine = seed_summary(df, metrics=("simpler_avg_all",)).set_index("model")["per_seed"]
        for model, text in zip(avg["model"], avg["per_seed"], strict=True):
            theirs, got = per_seed(text, name), per_seed(mine.get(model, "{}"), name)
            if theirs.keys() != got.keys() or any(abs(theirs[k] - got[k]) > 0.01
                                                  for k in theirs):
                raise AnalysisError(f"{name}: its partial successes differ from the run's "
                                    f"SIMPLER Avg-All of {model}")
    return df


def _part_episodes(folder: Path, table: pd.DataFrame, exported: bool) -> pd.DataFrame:
    """The test outcomes of one part: its episodes.csv where `exported` (every part holds
    one), else what its seeds.csv's cells stand for."""
    if exported:
        return read_episodes(folder / EPISODES_FILE, table, f"{folder.name}/{EPISODES_FILE}")
    return _episodes(table, f"{folder.name}/{FILE}")


def _pooled_paired(tables: list[pd.DataFrame]) -> pd.DataFrame:
    """Every part's per-seed McNemar rows, then per scope and pair of arms the pooled test of
    all of them (their discordant counts summed)."""
    rows = pd.concat(tables, ignore_index=True)
    rows = rows[rows["train_seed"] != "pooled"]
    out = []
    for (episodes, a, b), g in rows.groupby(["episodes", "a", "b"], sort=False):
        per_seed = {int(t.train_seed): McNemar(int(t.pairs), int(t.a_only), int(t.b_only),
                                               float(t.pvalue), bool(t.exact))
                    for t in g.sort_values("train_seed", key=lambda s: s.astype(int))
                    .itertuples()}
        pooled = mcnemar_counts(sum(t.a_only for t in per_seed.values()),
                                sum(t.b_only for t in per_seed.values()),
                                sum(t.pairs for t in per_seed.values()))
        out += paired_rows(PairedTest(per_seed, pooled), episodes, a, b)
    return pd.DataFrame(out, columns=list(PAIRED_COLUMNS))


def pool_runs(folders: list[Path]) -> tuple[dict, pd.DataFrame, pd.DataFrame,
                                           pd.DataFrame | None]:
    """(seeds.json, seeds.csv, paired.csv, episodes.csv) of exported seed runs of one recipe
    (RECIPE) with disjoint training seeds, as one run: the across-seed rows recomputed
    (`tables.seed_summary`) from every part's test episodes, every part's per-seed McNemar with
    the pooled test over all of them. Where every part holds its episodes.csv, all the seed
    table's metrics are pooled from those, and their union is the pooled episodes.csv;
    otherwise POOLED_METRICS from the outcomes each part's per-cell rows stand for (SIMPLER
    Avg-All needs the partial successes: POOL_NOTE) and no episodes.csv. AnalysisError, before
    anything is written, where the runs differ in their recipe or in their data (DATA, where
    recorded), share a training seed, or hold a grounding table. With --shared-stage1 each
    part's seeds share that part's Stage 1 (its digests are kept in stage1_sha256)."""
    if len(folders) < 2:
        raise AnalysisError("pooling needs at least two exported seed runs")
    runs = {f.name: read_run(f / RUN_FILE, f"{f.name}/{RUN_FILE}") for f in folders}
    if len(runs) < len(folders):
        raise AnalysisError("two of the runs to pool have one folder name")
    first_name, first = next(iter(runs.items()))
    seen: dict[int, str] = {}
    for folder, (name, run) in zip(folders, runs.items(), strict=True):
        differ = [k for k in RECIPE if run[k] != first[k]]
        if differ:
            raise AnalysisError(f"{name} and {first_name} differ in {', '.join(differ)}: only "
                                "runs of one recipe pool")
        if run["grounding"] or (folder / GROUNDING_FILE).is_file():
            raise AnalysisError(f"{name}: a run with --grounding does not pool (its grounding "
                                "table is not pooled)")
        for seed in run["train_seeds"]:
            if seed in seen:
                raise AnalysisError(f"{name} and {seen[seed]} both hold training seed {seed}")
            seen[seed] = name
    data = {}
    for key in DATA:  # where the parts record it, one value
        values = {run[key] for run in runs.values() if run[key] is not None}
        if len(values) > 1:
            raise AnalysisError(f"the runs differ in {key} ({', '.join(map(str, values))}): "
                                "only runs of one recipe on one data pool")
        data[key] = next(iter(values), None)
    tables = [read_seeds(f / FILE, f"{f.name}/{FILE}") for f in folders]
    exported = all((f / EPISODES_FILE).is_file() for f in folders)
    episodes = []
    for i, (folder, df) in enumerate(zip(folders, tables, strict=True)):
        rows = _part_episodes(folder, df, exported)
        # the expert ran the same test episodes in every part: counted once
        episodes.append(rows if i == 0 else rows[rows["model"].str.contains("@seed")])
    union = pd.concat(episodes, ignore_index=True)
    # with every episode, seeds.csv's own metrics; from the tables, those they can rebuild
    summary = seed_summary(union) if exported else seed_summary(union, metrics=POOLED_METRICS)
    paired = _pooled_paired([read_paired(f / PAIRED_FILE, f"{f.name}/{PAIRED_FILE}")
                             for f in folders])
    pooled_from = {}
    for name, run in runs.items():  # a part that was itself pooled lists its own parts
        pooled_from |= run["pooled_from"] or {name: run["train_seeds"]}
    run = {**{k: first[k] for k in RECIPE}, **data, "grounding": False,
           "train_seeds": sorted(seen),
           "stage1_trained_steps": [t for r in runs.values() for t in r["stage1_trained_steps"]],
           "stage1_sha256": sorted({h for r in runs.values() for h in r["stage1_sha256"]}),
           "pooled_from": pooled_from}
    return run, summary, paired, union[list(EPISODE_COLUMNS)] if exported else None


def add_part(target: Path, part: Path) -> dict:
    """Pool the exported seed run in `part` into the exported run `target` (a run folder of
    comparisons/seeds/): `target` then holds the pooled seeds.csv, paired.csv and seeds.json,
    and keeps each part's own tables in target/parts/<name>/ (`target`'s first tables as
    parts/<target's name>/; a part of `part`'s name is replaced). Returns the pooled run."""
    parts_dir = target / PARTS_DIR
    if not (target / RUN_FILE).is_file():
        raise AnalysisError(f"no exported seed run in {target} (its {RUN_FILE})")
    existing = sorted(p for p in parts_dir.iterdir() if p.is_dir()) if parts_dir.is_dir() \
        else [target]
    run, summary, paired, episodes = pool_runs([p for p in existing if p.name != part.name]
                                               + [part])
    if not parts_dir.is_dir():  # the first pooling: target's own tables become a part
        first = parts_dir / target.name
        first.mkdir(parents=True)
        for name in (*SEED_TABLES, EPISODES_FILE, RUN_FILE):
            if (target / name).is_file():
                shutil.move(target / name, first / name)
    shutil.rmtree(parts_dir / part.name, ignore_errors=True)
    shutil.copytree(part, parts_dir / part.name)
    summary.to_csv(target / FILE, index=False)
    paired.to_csv(target / PAIRED_FILE, index=False)
    (target / EPISODES_FILE).unlink(missing_ok=True)
    if episodes is not None:
        episodes.to_csv(target / EPISODES_FILE, index=False)
    (target / RUN_FILE).write_text(json.dumps(run, indent=1))
    return run
