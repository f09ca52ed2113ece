"""What a workspace holds: checkpoints, episode datasets, results stores."""

from __future__ import annotations

import contextlib
import json
import math
import sqlite3
from pathlib import Path

import pandas as pd

from tap_core import checkpoint
from tap_core.data.episode import list_episodes, read_meta
from tap_core.data.lerobot.format import INFO_MAX_BYTES
from tap_core.errors import CheckpointError, TapError
from tap_core.jsontypes import is_int, is_number
from tap_core.policies.spec import PolicyRef
from tap_core.store import LabelStore, meta_table

ID_COLUMN = "held-out inverse dynamics R² dx/dy/dz (oracle)"
RULE_COLUMN = "trained until (validation R² dx/dy/dz)"
AXES = ("dx", "dy", "dz")  # the translation dimensions both columns show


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
                     "MB": round(weights.stat().st_size / 1e6, 2), **stage1_quality(meta)})
    for folder in sorted(folders):
        model_type = _json(folder / "config.json").get("model_type", "?")
        rows.append({"checkpoint": f"{folder.relative_to(root)}/", "kind": "VLA folder",
                     "stage": f"{model_type}: load as qwen_fast:{folder.relative_to(root)}",
                     "step": None,
                     "MB": round(sum(w.stat().st_size for w in folder.glob("*.safetensors"))
                                 / 1e6, 2),
                     ID_COLUMN: "", RULE_COLUMN: ""})
    return pd.DataFrame(rows, columns=["checkpoint", "kind", "stage", "step", "MB", ID_COLUMN,
                                       RULE_COLUMN])


def stage1_quality(meta: dict) -> dict[str, str]:
    """A sidecar's two Stage 1 columns: its held-out inverse dynamics and its stopping rule
    ('' each where it has none)."""
    return {ID_COLUMN: inverse_dynamics_text(meta), RULE_COLUMN: stopping_rule_text(meta)}


def _number(value, spec: str = ".2f") -> str:
    """A JSON number as text, '?' for anything else (a sidecar is a file like any other)."""
    return format(value, spec) if is_number(value) and math.isfinite(value) else "?"


def stopping_rule_text(meta: dict) -> str:
    """A Stage 1 sidecar's stopping rule and where it stopped (`tap train --until-r2`), e.g.
    'R² 0.8: the rule, at step 16,000 (0.81/0.84/0.80)' or 'R² 0.8: not met by the 40,000-step
    bound (...)'; for a Stage 1 without the rule its fixed step count ('no R² rule: 5,000
    steps'); '' for any other checkpoint."""
    prov = meta.get("provenance") if isinstance(meta, dict) else None
    cfg = prov.get("train_config") if isinstance(prov, dict) else None
    rule = cfg.get("until_r2") if isinstance(cfg, dict) else None
    step = prov.get("step") if isinstance(prov, dict) else None
    at = f"{step:,}" if is_int(step) else "?"
    if rule is None:
        return f"no R² rule: {at} steps" if meta.get("stage") == "inverse_dynamics" else ""
    r2 = prov.get("val_r2") if isinstance(prov.get("val_r2"), dict) else {}
    how = {"until_r2": f"the rule, at step {at}",
           "steps": f"not met by the {at}-step bound"}.get(prov.get("stopped_by"), "?")
    return f"R² {_number(rule, 'g')}: {how} ({'/'.join(_number(r2.get(d)) for d in AXES)})"


def inverse_dynamics_text(meta: dict) -> str:
    """A Stage 1 sidecar's held-out R² of dx, dy, dz beside the linear oracle's
    (`tap evaluate-stage1 --write-sidecar`), e.g. '0.25/0.53/0.64 (0.89/0.90/0.95)'; '' when
    it has none. The sidecar is a file like any other: anything but a number reads '?'."""
    found = meta.get("inverse_dynamics") if isinstance(meta, dict) else None
    dims = found.get("dims") if isinstance(found, dict) else None
    if not isinstance(dims, dict):
        return ""

    def number(dim: str, key: str) -> str:
        return _number((dims.get(dim) or {}).get(key) if isinstance(dims.get(dim), dict)
                       else None)

    return (f"{'/'.join(number(d, 'r2') for d in AXES)} "
            f"({'/'.join(number(d, 'oracle_r2') for d in AXES)})")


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
    try:
        with contextlib.closing(sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro",
                                                uri=True)) as conn:
            return conn.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?",
                                (meta_table.name,)).fetchone() is not None
    except sqlite3.DatabaseError:  # not a database, or unreadable
        return False


SUMMARY_COLUMNS = ["run", "split", "model", "aliases", "task", "scenario", "episodes",
                   "success %", "partial %"]


def results_summary(store: Path) -> pd.DataFrame:
    """Episodes, success and partial rates (percent) of a results store per run kind, split,
    model, task and scenario. `run` keeps what is measured apart: `protocol` (the evaluation's
    scenarios), `sweep` (grid points) and `interactive` (the Perturbation page's runs). One
    checkpoint stored under several model names (the pages' `stage2`, the experiment's
    `tap_stage2`) is one model, shown under its most used name with the others in `aliases`."""
    from tap_core.evaluation.grids import sweep_point  # heavy: mujoco (tap_core.sim)

    empty = pd.DataFrame(columns=SUMMARY_COLUMNS)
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
    interactive = (df["extras.interactive"].fillna(False).astype(bool)
                   if "extras.interactive" in df else pd.Series(False, index=df.index))
    run = ["interactive" if i else "sweep" if sweep_point(sc) else "protocol"
           for i, sc in zip(interactive, df["scenario"], strict=True)]
    names, aliases = model_aliases(df[["model", "checkpoint"]], [Path(store).parent])
    df = df.assign(run=run, split=df["split"].fillna("unsplit"), model=df["model"].map(names),
                   success=df["success"].astype(float), partial=df["partial"].astype(float))
    out = (df.groupby(["run", "split", "model", "task", "scenario"])
           .agg(episodes=("uid", "size"), success=("success", "mean"),
                partial=("partial", "mean")).reset_index())
    order = {"protocol": 0, "sweep": 1, "interactive": 2}
    out = out.sort_values(["run", "split", "model", "task", "scenario"],
                          key=lambda c: c.map(order) if c.name == "run" else c)
    return out.assign(aliases=out["model"].map(lambda m: ", ".join(aliases.get(m, []))),
                      success=(100 * out.success).round(1), partial=(100 * out.partial).round(1)
                      ).rename(columns={"success": "success %", "partial": "partial %"}
                               )[SUMMARY_COLUMNS].reset_index(drop=True)


def model_aliases(rows: pd.DataFrame, roots: list[Path]) -> tuple[dict[str, str],
                                                                  dict[str, list[str]]]:
    """(model -> the name shown, shown name -> its other names) for (model, checkpoint) rows:
    names whose checkpoints have the same fingerprint (the weights' hash) are one checkpoint,
    shown under the name most rows use. A checkpoint that is not found here keeps its name."""
    def key(ckpt: str) -> str:
        try:
            return PolicyRef.parse(ckpt).resolve(roots).fingerprint()
        except (TapError, OSError):
            return f"unresolved:{ckpt}"

    prints = {c: key(c) for c in rows["checkpoint"].unique()}
    counts = rows.assign(print=rows["checkpoint"].map(prints)).groupby(
        ["print", "model"]).size().reset_index(name="n")
    names, aliases = {}, {}
    for _, group in counts.groupby("print"):
        group = group.sort_values(["n", "model"], ascending=[False, True])
        shown = group["model"].iloc[0]
        for model in group["model"]:
            names[model] = shown
        others = [m for m in group["model"] if m != shown]
        if others:
            aliases[shown] = sorted(set(aliases.get(shown, [])) | set(others))
    return names, aliases


def lerobot_datasets(root: Path) -> list[Path]:
    """LeRobot v3.0 dataset folders under `root` (a `meta/info.json` that says v3.0), not yet
    imported into `root/datasets/<name>`."""
    found = []
    for info in sorted(Path(root).rglob("meta/info.json")):
        if any(p.startswith(".") for p in info.relative_to(root).parts):
            continue  # a staging folder of an unpack or import under way
        try:
            if info.stat().st_size > INFO_MAX_BYTES:
                continue
            version = json.loads(info.read_text()).get("codebase_version")
        except (OSError, ValueError, AttributeError, RecursionError):
            continue
        folder = info.parent.parent
        if version == "v3.0" and not (Path(root) / "datasets" / folder.name).exists():
            found.append(folder)
    return found
