"""What a workspace holds: checkpoints, episode datasets, results stores."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import pandas as pd

from tap_core.data.episode import list_episodes, read_meta


def checkpoints(root: Path) -> pd.DataFrame:
    """One row per checkpoint (a `*.json` beside a `*.safetensors`) under root."""
    rows = []
    for weights in sorted(root.rglob("*.safetensors")):
        meta_file = weights.with_suffix(".json")
        meta = json.loads(meta_file.read_text()) if meta_file.is_file() else {}
        prov = meta.get("provenance", {})
        rows.append(
            {
                "checkpoint": str(weights.relative_to(root)),
                "stage": meta.get("stage", "?"),
                "step": prov.get("step"),
                "MB": round(weights.stat().st_size / 1e6, 2),
            }
        )
    return pd.DataFrame(rows, columns=["checkpoint", "stage", "step", "MB"])


def episodes(root: Path) -> pd.DataFrame:
    """One row per episode dataset folder: counts by source and task."""
    rows = []
    for ep in list_episodes(root) if root.exists() else []:
        meta = read_meta(ep)
        rows.append(
            {
                "dataset": str(ep.parent.parent.relative_to(root)),
                "source": meta.get("source"),
                "task": meta.get("task") or "(none)",
                "steps": meta.get("num_steps", 0),
            }
        )
    df = pd.DataFrame(rows, columns=["dataset", "source", "task", "steps"])
    if df.empty:
        return df
    return (
        df.groupby(["dataset", "source", "task"])
        .agg(episodes=("steps", "size"), steps=("steps", "sum"))
        .reset_index()
    )


def results_stores(root: Path) -> list[Path]:
    """SQLite results / label stores in the workspace: the `*.db` files holding the store's
    `tap_meta` table. Other databases are left out, and none is written to (opening one as a
    LabelStore would add the store's tables to it)."""
    return sorted(p for p in root.rglob("*.db") if _is_tap_store(p))


def _is_tap_store(path: Path) -> bool:
    import sqlite3

    from tap_core.store import meta_table

    try:
        with contextlib.closing(sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro",
                                                uri=True)) as conn:
            return conn.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?",
                                (meta_table.name,)).fetchone() is not None
    except sqlite3.DatabaseError:  # not a database, or unreadable
        return False


def results_summary(store: Path) -> pd.DataFrame:
    """Episodes, success and partial rates (percent) per model and task of a results store."""
    from tap_core.errors import TapError
    from tap_core.store import LabelStore

    empty = pd.DataFrame(columns=["model", "task", "episodes", "success %", "partial %"])
    try:
        store_ = LabelStore(f"sqlite:///{store}", read_only=True)
        try:
            df = store_.results()
        finally:
            store_.close()
    except TapError:
        return empty
    if df.empty:
        return empty
    df = df.assign(success=df["success"].astype(float), partial=df["partial"].astype(float))
    out = df.groupby(["model", "task"]).agg(episodes=("uid", "size"), success=("success", "mean"),
                                            partial=("partial", "mean")).reset_index()
    return out.assign(success=(100 * out.success).round(1), partial=(100 * out.partial).round(1)
                      ).rename(columns={"success": "success %", "partial": "partial %"})


def lerobot_datasets(root: Path) -> list[Path]:
    """LeRobot v3.0 dataset folders under `root` (a `meta/info.json` that says v3.0), not yet
    imported into `root/datasets/<name>`."""
    import json

    found = []
    for info in sorted(Path(root).rglob("meta/info.json")):
        try:
            version = json.loads(info.read_text()).get("codebase_version")
        except (OSError, ValueError, AttributeError):
            continue
        folder = info.parent.parent
        if version == "v3.0" and not (Path(root) / "datasets" / folder.name).exists():
            found.append(folder)
    return found
