"""Label export: every episode of a LabelStore with each annotator's latest label, the
adjudicated and gold ones and the full label history, as JSON (lossless: an import gives the
store back) or CSV (one row per episode; cells a spreadsheet would run as a formula quoted)."""

from __future__ import annotations

import csv
import io
import json
from typing import Any

from tap_core.store import EPISODE_FIELDS, LABEL_FIELDS, SCHEMA_VERSION, LabelStore, now_iso

FORMAT = "tap-labels"
EPISODE_EXPORT = (
    "uid",
    "source",
    *(f for f in EPISODE_FIELDS if f not in ("uid", "source", "created_at")),
    "created_at",
)
LABEL_EXPORT = LABEL_FIELDS
LABEL_FIELDS_CSV = ("category", "subtype", "onset_frame", "confidence", "note", "created_at", "uid",
                    "suggestion_shown")

SPECIAL = {"adjudicator": "adjudicated", "gold": "gold"}  # role -> its CSV column group


def _latest(labels: list[dict[str, Any]]) -> dict[str, Any]:
    """Each annotator's current label, and the adjudicated and gold ones (the store's order:
    the last is current)."""
    by_annotator: dict[str, dict[str, Any]] = {}
    special: dict[str, dict[str, Any] | None] = dict.fromkeys(SPECIAL.values())
    for lab in labels:
        if lab["role"] in SPECIAL:
            special[SPECIAL[lab["role"]]] = lab
        else:
            by_annotator[lab["annotator"]] = lab
    return {"labels": by_annotator, **special}


def export_records(store: LabelStore, labelled_only: bool = False) -> list[dict[str, Any]]:
    """Per episode (only those with a label or an undo, with `labelled_only`): `episode` (this
    store's id, shown on the pages as #N; an import ignores it), its fields, the latest label
    of each annotator, the adjudicated label and the full history (labels and undos, oldest
    first)."""
    current: dict[int, list[dict[str, Any]]] = {}
    for lab in store.labels():
        current.setdefault(lab.episode_id, []).append(_label_dict(lab.to_dict()))
    history: dict[int, list[dict[str, Any]]] = {}
    for lab in store.all_history():
        history.setdefault(lab.episode_id, []).append(_label_dict(lab.to_dict()))
    records = []
    for ep in store.episodes():
        if labelled_only and ep["id"] not in history:
            continue
        rec = {"episode": ep["id"], **{k: ep[k] for k in EPISODE_EXPORT}}
        rec.update(_latest(current.get(ep["id"], [])))
        rec["history"] = history.get(ep["id"], [])
        records.append(rec)
    return records


def _label_dict(lab: dict[str, Any]) -> dict[str, Any]:
    return {k: lab[k] for k in LABEL_EXPORT}


def export_json(store: LabelStore) -> str:
    """The store's episodes and labels as a JSON document (lossless)."""
    doc = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "exported_at": now_iso(),
        "episodes": export_records(store),
    }
    return json.dumps(doc, indent=1)


# Cells a spreadsheet would run as a formula (OWASP's CSV injection list) get a leading quote,
# and so does a cell that starts with a quote, so reading them back is lossless.
FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def neutralise(value: Any) -> Any:
    """A text cell made safe for a spreadsheet (numbers are left as they are)."""
    if isinstance(value, str) and value.startswith((*FORMULA_STARTS, "'")):
        return "'" + value
    return value


def restore_cell(value: Any) -> Any:
    """The text `neutralise` was given."""
    if isinstance(value, str) and value[:1] == "'" and value[1:2] in (*FORMULA_STARTS, "'"):
        return value[1:]
    return value


def export_csv(store: LabelStore, labelled_only: bool = True) -> str:
    """One row per labelled episode (every episode with `labelled_only=False`): `episode`, the
    store's id the pages show as #N (informational: an import matches episodes by uid and
    fields), its fields, `<annotator>.<field>` columns with each annotator's latest label, and
    `adjudicated.<field>` columns (plus adjudicated.by)."""
    records = export_records(store, labelled_only)
    annotators = sorted({a for r in records for a in r["labels"]})
    header = ["episode", *(k for k in EPISODE_EXPORT if k not in ("suggestion", "extras"))]
    header += ["suggestion.category", "suggestion.subtype", "suggestion.evidence", "extras"]
    header += [f"{a}.{f}" for a in annotators for f in LABEL_FIELDS_CSV]
    for group in SPECIAL.values():
        header += [f"{group}.{f}" for f in LABEL_FIELDS_CSV] + [f"{group}.by"]
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow([neutralise(h) for h in header])
    for r in records:
        row = {k: r[k] for k in EPISODE_EXPORT if k not in ("suggestion", "extras")}
        row["episode"] = r["episode"]
        sugg = r["suggestion"] or {}
        for f in ("category", "subtype", "evidence"):
            row[f"suggestion.{f}"] = sugg.get(f)
        row["extras"] = json.dumps(r["extras"])
        for a, lab in r["labels"].items():
            row.update({f"{a}.{f}": lab[f] for f in LABEL_FIELDS_CSV})
        for group in SPECIAL.values():
            if r[group]:
                row.update({f"{group}.{f}": r[group][f] for f in LABEL_FIELDS_CSV})
                row[f"{group}.by"] = r[group]["annotator"]
        writer.writerow([neutralise(row.get(h)) for h in header])
    return buf.getvalue()
