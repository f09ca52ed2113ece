"""Label import: an exported JSON or CSV document from another annotator, checked whole
(`label_checks`) and merged into a LabelStore in one transaction, without duplicates (episodes
matched by uid, else by their identifying fields; labels by uid)."""

from __future__ import annotations

import csv
import io
import json
import uuid
from dataclasses import dataclass
from typing import Any

import sqlalchemy as sa

from tap_core.errors import LabelStoreError
from tap_core.failures.label_checks import cell_value, checked_record
from tap_core.failures.label_export import (
    EPISODE_EXPORT,
    FORMAT,
    LABEL_FIELDS_CSV,
    SPECIAL,
    restore_cell,
)
from tap_core.jsontypes import is_int
from tap_core.store import SCHEMA_VERSION, LabelStore

MATCH_FIELDS = ("source", "model", "checkpoint", "task", "scenario", "seed", "trial", "video")


@dataclass
class MergeReport:
    """What an import added and what it recognised as already stored."""

    episodes_added: int = 0
    episodes_matched: int = 0
    labels_added: int = 0
    labels_skipped: int = 0  # already present (same uid or same current label)


def import_labels(
    store: LabelStore, text: str | bytes, kind: str | None = None, name: str = "label file",
    imported_by: str | None = None,
) -> MergeReport:
    """Merge an exported JSON or CSV document (`kind` "json"/"csv", guessed when None) in one
    transaction: the whole file is checked first, and a bad record anywhere merges nothing.
    Its labels keep the file's annotators and are marked as imported by `imported_by`. Errors
    name the file (`name`), the record and the field."""
    records = parse_labels(text, kind, name)
    report = MergeReport()
    try:
        with store.transaction():
            store.serialize_merges()  # concurrent merges of one file: as if one after another
            index = _EpisodeIndex(store)
            for i, rec in enumerate(records):
                try:
                    _merge_record(store, rec, report, index, imported_by)
                except LabelStoreError as err:
                    raise LabelStoreError(f"{name}, {_where(rec, i)}: {err}; nothing of "
                                          f"{name} was merged") from err
    except (sa.exc.SQLAlchemyError, ValueError, TypeError, OverflowError) as err:
        raise LabelStoreError(f"{name}: the store refused the merge ({str(err).splitlines()[0]});"
                              f" nothing of {name} was merged") from err
    return report


def parse_labels(text: str | bytes, kind: str | None = None, name: str = "label file"
                 ) -> list[dict[str, Any]]:
    """The records of an exported JSON or CSV document, each checked field by field; raises
    LabelStoreError naming the file, the record (row) and the field. Writes nothing."""
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8-sig")
        except UnicodeDecodeError as err:
            raise LabelStoreError(f"{name} is not UTF-8 text (byte {err.start} is "
                                  f"{text[err.start:err.start + 1]!r}); export it again as "
                                  "UTF-8") from err
    kind = kind or ("json" if text.lstrip().startswith("{") else "csv")
    if kind == "json":
        records = _records_from_json(text, name)
    elif kind == "csv":
        records = _records_from_csv(text, name)
    else:
        raise LabelStoreError(f"{name}: label file kind {kind!r} is not json or csv")
    return [checked_record(rec, f"{name}, {_where(rec, i)}") for i, rec in enumerate(records)]


def _where(rec: Any, i: int) -> str:
    """How an error names a record: its CSV row (header = row 1) or its JSON position."""
    if isinstance(rec, dict) and "_row" in rec:
        return f"row {rec['_row']}"
    uid = rec.get("uid") if isinstance(rec, dict) else None
    return f"episodes[{i}]" + (f" (uid {uid!r})" if isinstance(uid, str) else "")


def _records_from_json(text: str, name: str) -> list[Any]:
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as err:
        raise LabelStoreError(f"{name} is not valid JSON: {err}") from err
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise LabelStoreError(f"{name} is not a {FORMAT!r} export (no format: {FORMAT!r} key)")
    version = doc.get("schema_version", 0)
    if not is_int(version):
        raise LabelStoreError(f"{name}, field 'schema_version': {version!r} is not a whole "
                              f"number (this workbench writes {SCHEMA_VERSION})")
    if version > SCHEMA_VERSION:
        raise LabelStoreError(
            f"{name} has schema version {version}, newer than {SCHEMA_VERSION}; upgrade "
            "tap-workbench to import it"
        )
    records = doc.get("episodes", [])
    if not isinstance(records, list):
        raise LabelStoreError(f"{name}, field 'episodes': must be a list of episode objects, "
                              f"got {type(records).__name__}")
    return records


def _records_from_csv(text: str, name: str) -> list[dict[str, Any]]:
    """The rows of an exported CSV; rows are numbered as a spreadsheet shows them (header 1)."""
    reader = csv.DictReader(io.StringIO(text, newline=""), strict=True)  # an unclosed quote too
    try:
        if not reader.fieldnames or "uid" not in reader.fieldnames:
            raise LabelStoreError(f"{name}: CSV has no 'uid' column; is it a `tap labels export` "
                                  "CSV?")
        reader.fieldnames = [restore_cell(f) for f in reader.fieldnames]
        return [_csv_record({k: restore_cell(v) for k, v in row.items()}, i, name)
                for i, row in enumerate(reader, start=2)]
    except csv.Error as err:
        raise LabelStoreError(f"{name}, line {reader.line_num}: not a readable CSV ({err})"
                              ) from err


def _csv_record(row: dict[str | None, Any], line: int, name: str) -> dict[str, Any]:
    """One CSV row as an export record (cells still text; _checked_record converts them)."""
    if None in row:
        raise LabelStoreError(f"{name}, row {line}: more cells than the header has columns")
    rec: dict[str, Any] = {k: cell_value(row.get(k)) for k in EPISODE_EXPORT
                           if k not in ("suggestion", "extras")}
    rec["_row"] = line
    sugg = {f: cell_value(row.get(f"suggestion.{f}")) for f in ("category", "subtype", "evidence")}
    rec["suggestion"] = sugg if sugg["category"] else None
    try:
        rec["extras"] = json.loads(row.get("extras") or "{}")
    except (json.JSONDecodeError, RecursionError) as err:
        raise LabelStoreError(f"{name}, row {line}, field 'extras': not JSON ({err}); expected "
                              "an object such as {{}}") from err
    labels = []
    prefixes = {c.rsplit(".", 1)[0] for c in row if c and c.endswith(".category")}
    for p in sorted(prefixes - {"suggestion"}):
        lab = {f: cell_value(row.get(f"{p}.{f}")) for f in LABEL_FIELDS_CSV}
        if not lab["category"]:
            continue
        role = next((r for r, g in SPECIAL.items() if g == p), "annotator")
        lab.update(annotator=row.get(f"{p}.by") if role != "annotator" else p, role=role,
                   kind="label", _prefix=p)
        labels.append(lab)
    rec["history"] = labels
    return rec



class _EpisodeIndex:
    """The store's episodes by identity (MATCH_FIELDS), built once per merge so that matching
    a record is a dictionary lookup: an import is linear in its records."""

    def __init__(self, store: LabelStore) -> None:
        self.by_key: dict[tuple, list[int]] = {}
        for e in store.episodes():
            self.add(e, e["id"])

    def add(self, fields: dict[str, Any], ep_id: int) -> None:
        self.by_key.setdefault(tuple(fields.get(k) for k in MATCH_FIELDS), []).append(ep_id)

    def match(self, store: LabelStore, rec: dict[str, Any]) -> int | None:
        """By uid when the record has one (a uid not stored is a new episode, never matched
        by its fields); without one, by identity, refusing a record that matches several."""
        if rec.get("uid"):
            return store.episode_by_uid(rec["uid"])
        found = self.by_key.get(tuple(rec.get(k) for k in MATCH_FIELDS), [])
        if len(found) > 1:
            raise LabelStoreError(f"it has no uid and matches {len(found)} stored episodes "
                                  f"(ids {', '.join(map(str, found[:5]))}) by "
                                  f"{', '.join(MATCH_FIELDS)}; give it the uid of the one meant")
        return found[0] if found else None


def _merge_record(store: LabelStore, rec: dict[str, Any], report: MergeReport,
                  index: _EpisodeIndex, imported_by: str | None = None) -> None:
    ep_id = index.match(store, rec)
    if ep_id is None:
        fields = {k: rec.get(k) for k in EPISODE_EXPORT}
        ep_id = store.add_episode(**fields)
        index.add(fields, ep_id)
        report.episodes_added += 1
    else:
        report.episodes_matched += 1
    current = {(lab.annotator, lab.role): lab for lab in store.labels(ep_id)}
    for lab in rec["history"]:
        if lab.get("uid"):
            added = store.insert_history(ep_id, lab, imported_by=imported_by)
        else:
            same = current.get((lab["annotator"], lab["role"]))
            added = not (
                same
                and (same.category, same.subtype, same.onset_frame)
                == (lab["category"], lab["subtype"], lab["onset_frame"])
            )
            if added:
                store.insert_history(ep_id, {**lab, "uid": str(uuid.uuid4()),
                                             "created_at": None}, imported_by=imported_by)
        report.labels_added += int(added)
        report.labels_skipped += int(not added)
