"""What a workspace holds: checkpoints, episode datasets, results stores."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import pandas as pd

from tap_core import checkpoint
from tap_core.data.episode import list_episodes, read_meta
from tap_core.errors import CheckpointError


def checkpoints(root: Path) -> pd.DataFrame:
    """One row per policy under root: a TAP checkpoint (a `*.safetensors` with its `*.json`
    sidecar), or a VLA folder (`config.json` beside the weights, as a Qwen2.5-VL + FAST
    folder has) listed once with the spec that loads it. Files are only read: sidecars through
    `checkpoint.read_sidecar`, a folder's config.json as JSON."""
    rows, folders = [], set()
    for weights in sorted(root.rglob("*.safetensors")):
        if (weights.parent / "config.json").is_file():
            folders.add(weights.parent)
            continue
        try:
            meta = checkpoint.read_sidecar(weights)
        except CheckpointError:
            meta = {"stage": "? (no readable sidecar)"}
        rows.append({"checkpoint": str(weights.relative_to(root)), "kind": "TAP",
                     "stage": str(meta.get("stage", "?")),
                     "step": (meta.get("provenance") or {}).get("step"),
                     "MB": round(weights.stat().st_size / 1e6, 2)})
    for folder in sorted(folders):
        model_type = _json(folder / "config.json").get("model_type", "?")
        rows.append({"checkpoint": f"{folder.relative_to(root)}/", "kind": "VLA folder",
                     "stage": f"{model_type}: load as qwen_fast:{folder.relative_to(root)}",
                     "step": None,
                     "MB": round(sum(w.stat().st_size for w in folder.glob("*.safetensors"))
                                 / 1e6, 2)})
    return pd.DataFrame(rows, columns=["checkpoint", "kind", "stage", "step", "MB"])


def _json(path: Path) -> dict:
    """A JSON object from a file, or {} when it is missing or not an object."""
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError):
        return {}
    return value if isinstance(value, dict) else {}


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
