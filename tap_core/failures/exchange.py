"""Moving labels and videos in and out of a LabelStore.

Export: JSON (every episode with each annotator's latest label, the adjudicated label and the
full label history, so an import is lossless) and CSV (one row per episode with the latest
label of each annotator and the adjudicated label). Import: either file from another annotator,
merged without duplicates (episodes matched by uid, else by their identifying fields; labels by
uid). Video import: a folder of MP4s (a real robot's, say) with an optional metadata CSV; files
that are corrupt, empty or not video are listed with the reason and skipped."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import numpy as np
import sqlalchemy as sa

from tap_core.errors import LabelStoreError
from tap_core.jsontypes import is_int
from tap_core.store import (
    EPISODE_FIELDS,
    LABEL_FIELDS,
    NOTE_MAX,
    ROLES,
    SCHEMA_VERSION,
    SOURCES,
    TEXT_MAX,
    LabelStore,
    check_annotator,
    check_note,
    check_time,
    now_iso,
)
from tap_core.taxonomy import validate

FORMAT = "tap-labels"
MAX_DEPTH = 16  # how deeply an imported record's suggestion or extras may nest
MATCH_FIELDS = ("source", "model", "checkpoint", "task", "scenario", "seed", "trial", "video")
EPISODE_EXPORT = (
    "uid",
    "source",
    *(f for f in EPISODE_FIELDS if f not in ("uid", "source", "created_at")),
    "created_at",
)
LABEL_EXPORT = LABEL_FIELDS
LABEL_FIELDS_CSV = ("category", "subtype", "onset_frame", "confidence", "note", "created_at", "uid",
                    "suggestion_shown")
VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov")


@dataclass
class MergeReport:
    """What an import added and what it recognised as already stored."""

    episodes_added: int = 0
    episodes_matched: int = 0
    labels_added: int = 0
    labels_skipped: int = 0  # already present (same uid or same current label)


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
    store's id, shown on the pages as #N; an import ignores it), its fields, the latest label of each annotator, the adjudicated label and the full history (labels and
    undos, oldest first)."""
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
    return [_checked_record(rec, f"{name}, {_where(rec, i)}") for i, rec in enumerate(records)]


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
    rec: dict[str, Any] = {k: _cell(row.get(k)) for k in EPISODE_EXPORT
                           if k not in ("suggestion", "extras")}
    rec["_row"] = line
    sugg = {f: _cell(row.get(f"suggestion.{f}")) for f in ("category", "subtype", "evidence")}
    rec["suggestion"] = sugg if sugg["category"] else None
    try:
        rec["extras"] = json.loads(row.get("extras") or "{}")
    except (json.JSONDecodeError, RecursionError) as err:
        raise LabelStoreError(f"{name}, row {line}, field 'extras': not JSON ({err}); expected "
                              "an object such as {{}}") from err
    labels = []
    prefixes = {c.rsplit(".", 1)[0] for c in row if c and c.endswith(".category")}
    for p in sorted(prefixes - {"suggestion"}):
        lab = {f: _cell(row.get(f"{p}.{f}")) for f in LABEL_FIELDS_CSV}
        if not lab["category"]:
            continue
        role = next((r for r, g in SPECIAL.items() if g == p), "annotator")
        lab.update(annotator=row.get(f"{p}.by") if role != "annotator" else p, role=role,
                   kind="label", _prefix=p)
        labels.append(lab)
    rec["history"] = labels
    return rec


def _cell(value: str | None) -> str | None:
    return None if value is None or value == "" else value


# ---- field checks: every value the store would refuse is refused here, by name ------------

_MAX_INT = 2**63 - 1
_TEXT_FIELDS = ("model", "checkpoint", "task", "scenario", "instruction")


def _checked_record(rec: Any, where: str) -> dict[str, Any]:
    """The record with typed, validated fields; LabelStoreError naming `where` and the field."""
    if not isinstance(rec, dict):
        raise LabelStoreError(f"{where}: an episode record must be an object, got "
                              f"{type(rec).__name__}")
    out: dict[str, Any] = {"uid": _text(rec.get("uid"), where, "uid", max_len=36)}
    source = rec.get("source") or "sim"
    if source not in SOURCES:
        raise LabelStoreError(f"{where}, field 'source': {source!r} is not one of "
                              f"{', '.join(SOURCES)}")
    out["source"] = source
    for key in _TEXT_FIELDS:
        out[key] = _text(rec.get(key), where, key, max_len=TEXT_MAX) or ""
    for key in ("seed", "trial", "steps"):
        out[key] = _whole(rec.get(key), where, key)
    for key in ("success", "partial"):
        out[key] = _flag(rec.get(key), where, key)
    for key in ("video", "trace"):
        out[key] = check_media_path(_text(rec.get(key), where, key), f"{where}, field {key!r}")
    out["created_at"] = _time(rec.get("created_at"), where, "created_at")
    for key in ("suggestion", "extras"):
        value = rec.get(key)
        if value is not None and not isinstance(value, dict):
            raise LabelStoreError(f"{where}, field {key!r}: must be an object, got "
                                  f"{type(value).__name__}")
        if _depth(value) > MAX_DEPTH:
            raise LabelStoreError(f"{where}, field {key!r}: nested deeper than {MAX_DEPTH} "
                                  "levels")
        out[key] = value if key == "suggestion" else (value or {})
    out["history"] = _checked_history(rec, where)
    return out


def _depth(value: Any, limit: int = 64) -> int:
    """How deeply `value` nests (lists and objects), counted without recursion, up to
    `limit` + 1."""
    deepest, todo = 0, [(value, 1)]
    while todo:
        item, depth = todo.pop()
        if not isinstance(item, (dict, list)):
            continue
        deepest = max(deepest, depth)
        if deepest > limit:
            break
        todo.extend((v, depth + 1) for v in (item.values() if isinstance(item, dict) else item))
    return deepest


def _checked_history(rec: dict[str, Any], where: str) -> list[dict[str, Any]]:
    history = rec.get("history")
    field_name = "history"
    if history is None:  # a hand-written file without history: take the latest labels
        latest = rec.get("labels") or {}
        if not isinstance(latest, dict):
            raise LabelStoreError(f"{where}, field 'labels': must be an object of annotator -> "
                                  "label")
        history = list(latest.values()) + [rec[g] for g in SPECIAL.values() if rec.get(g)]
        field_name = "labels"
    if not isinstance(history, list):
        raise LabelStoreError(f"{where}, field {field_name!r}: must be a list of labels")
    return [_checked_label(lab, where, field_name, i) for i, lab in enumerate(history)]


def _checked_label(lab: Any, where: str, field_name: str, i: int) -> dict[str, Any]:
    if not isinstance(lab, dict):
        raise LabelStoreError(f"{where}, field '{field_name}[{i}]': a label must be an object")
    prefix = f"{lab['_prefix']}." if "_prefix" in lab else f"{field_name}[{i}]."

    def at(f: str) -> str:  # the field's name as the file spells it
        return prefix + f

    out = {"uid": _text(lab.get("uid"), where, at("uid"), max_len=36),
           "annotator": _text(lab.get("annotator"), where, at("annotator")),
           "role": lab.get("role") or "annotator", "kind": lab.get("kind") or "label",
           "category": _text(lab.get("category"), where, at("category")),
           "subtype": _text(lab.get("subtype"), where, at("subtype")),
           "onset_frame": _whole(lab.get("onset_frame"), where, at("onset_frame")),
           "confidence": _number(lab.get("confidence"), where, at("confidence")),
           "note": _text(lab.get("note"), where, at("note"), max_len=NOTE_MAX) or "",
           "created_at": _time(lab.get("created_at"), where, at("created_at")),
           "suggestion_shown": _flag(lab.get("suggestion_shown"), where,
                                     at("suggestion_shown"))}
    try:
        out["annotator"] = check_annotator(out["annotator"] or "")
        check_note(out["note"])
        if out["role"] not in ROLES:
            raise LabelStoreError(f"role {out['role']!r} is not one of {', '.join(ROLES)}")
        if out["kind"] not in ("label", "undo"):
            raise LabelStoreError(f"kind {out['kind']!r} is not label or undo")
        if out["kind"] == "label":
            validate(out["category"], out["subtype"])
    except LabelStoreError as err:
        raise LabelStoreError(f"{where}, label {at('*')}: {err}") from err
    if out["onset_frame"] is not None and out["onset_frame"] < 0:
        raise LabelStoreError(f"{where}, field {at('onset_frame')!r}: must be >= 0")
    if out["confidence"] is not None and not 0.0 <= out["confidence"] <= 1.0:
        raise LabelStoreError(f"{where}, field {at('confidence')!r}: {out['confidence']} must "
                              "lie in [0, 1]")
    if out["uid"] and not out["created_at"]:
        raise LabelStoreError(f"{where}, field {at('created_at')!r}: a label with a uid needs "
                              "its time")
    return out


def _text(value: Any, where: str, key: str, max_len: int | None = None) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str):
        raise LabelStoreError(f"{where}, field {key!r}: {value!r} is not text")
    if "\x00" in value:
        raise LabelStoreError(f"{where}, field {key!r}: contains a NUL character")
    if max_len is not None and len(value) > max_len:
        raise LabelStoreError(f"{where}, field {key!r}: longer than {max_len} characters")
    return value


def _time(value: Any, where: str, key: str) -> str | None:
    text = _text(value, where, key, max_len=64)
    if text is None:
        return None
    try:
        return check_time(text)
    except LabelStoreError as err:
        raise LabelStoreError(f"{where}, field {key!r}: {err}") from None


def _whole(value: Any, where: str, key: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, str):
        try:
            value = int(value.strip())
        except ValueError:
            raise LabelStoreError(f"{where}, field {key!r}: {value!r} is not a whole number"
                                  ) from None
    if not is_int(value):
        raise LabelStoreError(f"{where}, field {key!r}: {value!r} is not a whole number")
    if abs(value) > _MAX_INT:
        raise LabelStoreError(f"{where}, field {key!r}: {value} is out of range (64-bit)")
    return value


def _number(value: Any, where: str, key: str) -> float | None:
    if value is None:
        return None
    try:
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise ValueError
        number = float(value)
    except (ValueError, OverflowError):
        raise LabelStoreError(f"{where}, field {key!r}: {value!r} is not a number") from None
    return number


def _flag(value: Any, where: str, key: str) -> bool | None:
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lower() in ("true", "1", "false", "0"):
        return value.strip().lower() in ("true", "1")
    raise LabelStoreError(f"{where}, field {key!r}: {value!r} is not true/false")


def check_media_path(path: str | None, where: str) -> str | None:
    """A stored video / trace path must be relative and stay below its root: no absolute
    path, no `..` (a label file must not make the page serve other local files)."""
    if path is None:
        return None
    parts = PurePosixPath(path.replace("\\", "/")).parts
    if PureWindowsPath(path).drive or path.startswith(("/", "\\")) or ".." in parts:
        raise LabelStoreError(f"{where}: media path {path!r} must be relative to the workspace "
                              "and must not contain '..'")
    return path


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


# ---- videos from elsewhere ----------------------------------------------------------------


@dataclass
class VideoImportReport:
    """Imported videos (path, episode id) and skipped files (path, reason)."""

    imported: list[tuple[str, int]] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)


def probe_video(path: Path) -> tuple[dict[str, Any] | None, str]:
    """(ffmpeg metadata, "") for a readable video with at least one frame, else (None, reason)."""
    import imageio_ffmpeg

    if path.suffix.lower() not in VIDEO_SUFFIXES:
        return None, f"not a video file (suffix {path.suffix or 'none'!r}; allowed: mp4, m4v, mov)"
    if path.stat().st_size == 0:
        return None, "empty file (0 bytes)"
    gen = imageio_ffmpeg.read_frames(str(path))
    try:
        meta = next(gen)
        next(gen)
    except StopIteration:
        return None, "no video frames"
    except (OSError, RuntimeError, ValueError) as err:
        return None, f"corrupt or unreadable video: {str(err).splitlines()[0][:160]}"
    finally:
        gen.close()
    return meta, ""


def _read_metadata(csv_path: Path | None) -> dict[str, dict[str, str]]:
    """Rows of the metadata CSV by their 'file' cell; LabelStoreError naming the file."""
    if csv_path is None:
        return {}
    try:
        text = Path(csv_path).read_bytes().decode("utf-8-sig")
    except FileNotFoundError:
        raise LabelStoreError(f"metadata CSV {csv_path} does not exist; give a CSV with a "
                              "'file' column, or leave it empty") from None
    except IsADirectoryError:
        raise LabelStoreError(f"metadata CSV {csv_path} is a folder, not a CSV file") from None
    except UnicodeDecodeError as err:
        raise LabelStoreError(f"metadata CSV {csv_path} is not UTF-8 text (byte {err.start})"
                              ) from err
    reader = csv.DictReader(io.StringIO(text, newline=""), strict=True)  # an unclosed quote too
    try:
        if not reader.fieldnames or "file" not in reader.fieldnames:
            raise LabelStoreError(f"metadata CSV {csv_path.name} needs a 'file' column")
        rows = {}
        for i, row in enumerate(reader, start=2):
            if None in row or not row.get("file"):
                raise LabelStoreError(f"metadata CSV {csv_path.name}, row {i}: needs a 'file' "
                                      "cell and no more cells than the header has columns")
            _video_fields(row, f"metadata CSV {csv_path.name}, row {i}")
            rows[row["file"]] = row
        return rows
    except csv.Error as err:
        raise LabelStoreError(f"metadata CSV {csv_path.name}, line {reader.line_num}: not a "
                              f"readable CSV ({err})") from err


def import_videos(
    store: LabelStore,
    folder: Path,
    dest: Path,
    metadata_csv: Path | None = None,
    media_root: Path | None = None,
) -> VideoImportReport:
    """Import every MP4 under `folder` as a failure episode (source "import"); videos are copied
    into `dest` (H.264 kept, other codecs re-encoded to H.264 for the browser) and stored
    relative to `media_root` (default: dest's parent). Metadata CSV columns: file (required),
    model, task, scenario, seed, trial, success, instruction; other columns go to extras."""
    folder, dest = Path(folder), Path(dest)
    if not folder.is_dir():
        raise LabelStoreError(f"video folder {folder} does not exist or is not a folder")
    meta_rows = _read_metadata(metadata_csv)
    report = VideoImportReport()
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p != metadata_csv)
    inside = folder.resolve()
    for path in files:
        rel = str(path.relative_to(folder))
        if inside not in path.resolve().parents:  # a symlink to a file elsewhere
            report.skipped.append((rel, f"resolves to {path.resolve()}, outside the imported "
                                        f"folder {folder}; only files inside it are imported"))
            continue
        info, reason = probe_video(path)
        if info is None:
            report.skipped.append((rel, reason))
            continue
        digest = _sha256(path)
        uid = f"video-{digest[:30]}"
        existing = store.episode_by_uid(uid)
        if existing is not None:
            report.skipped.append((rel, f"already imported as episode {existing}"))
            continue
        target = _copy_h264(path, dest / f"{path.stem}-{digest[:8]}.mp4", info)
        row = meta_rows.get(rel) or meta_rows.get(path.name) or {}
        ep_id = store.add_episode(
            **_video_episode(row, info, target, media_root or dest.parent, uid, rel)
        )
        report.imported.append((rel, ep_id))
    listed = set(meta_rows) - {str(p.relative_to(folder)) for p in files} - {p.name for p in files}
    report.skipped += [
        (name, "listed in the metadata CSV but not found") for name in sorted(listed)
    ]
    return report


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _copy_h264(src: Path, target: Path, info: dict[str, Any]) -> Path:
    target.parent.mkdir(parents=True, exist_ok=True)
    if str(info.get("codec", "")).startswith("h264"):
        shutil.copy2(src, target)
        return target
    import imageio.v3 as iio

    from tap_core.video import write_mp4

    return write_mp4(target, iio.imread(src), fps=float(info.get("fps") or 5))


def _video_fields(row: dict[str, str], where: str) -> dict[str, Any]:
    """seed, trial and success of a metadata row, typed; LabelStoreError naming the field."""
    out: dict[str, Any] = {}
    for key in ("seed", "trial"):
        out[key] = _whole(_cell((row.get(key) or "").strip()), where, key)
    success = (row.get("success") or "").strip().lower()
    if success and success not in ("1", "true", "yes", "0", "false", "no"):
        raise LabelStoreError(f"{where}, field 'success': {row['success']!r} is not one of "
                              "true/false, yes/no, 1/0")
    out["success"] = None if not success else success in ("1", "true", "yes")
    return out


def _video_episode(
    row: dict[str, str], info: dict[str, Any], target: Path, media_root: Path, uid: str, rel: str
) -> dict[str, Any]:
    known = ("file", "model", "task", "scenario", "seed", "trial", "success", "instruction")
    extras = {k: v for k, v in row.items() if k not in known and v not in (None, "")}
    extras.update(
        original=rel,
        fps=info.get("fps"),
        size=list(info.get("size") or []),
        duration_s=info.get("duration"),
    )
    try:
        video = str(target.resolve().relative_to(media_root.resolve()))
    except ValueError:
        raise LabelStoreError(f"video destination {target} lies outside the media root "
                              f"{media_root}; copy imported videos into the workspace") from None
    return {
        "source": "import",
        "uid": uid,
        "video": video,
        "model": row.get("model") or "",
        "task": row.get("task") or "",
        "scenario": row.get("scenario") or "",
        **_video_fields(row, f"metadata for {rel}"),
        "instruction": row.get("instruction") or "",
        "extras": extras,
    }


# ---- workbench episodes (a LeRobot import: real-robot data) into the failure queue ---------


def queue_summary(store: LabelStore, queued: list[tuple[str, int]]) -> str:
    """What queueing did, in words: how many entered the failure queue (failures and episodes
    of unknown outcome) and how many successes were stored but kept out of it."""
    outcomes = [store.episode(ep_id).get("success") for _, ep_id in queued]
    failures = sum(1 for o in outcomes if o is not True)
    successes = len(outcomes) - failures
    text = f"{failures} {'is' if failures == 1 else 'are'} in the failure queue"
    if successes:
        text += (f" ({successes} successful {'episode is' if successes == 1 else 'episodes are'}"
                 " stored but not queued for failure labelling)")
    return text


def queue_episodes(store: LabelStore, episode_dirs: list[Path], dest: Path,
                   media_root: Path) -> list[tuple[str, int]]:
    """Put workbench episodes (e.g. a LeRobot dataset's, once imported) into the failure queue
    as source "import" items (outcome unknown unless the dataset records it), each with an H.264 video of its frames in
    `dest`. The episode folder (relative to `media_root`) is kept in extras `episode_dir`, so
    the label export can write the episode back with its labels. The uid comes from the
    folder's name and metadata, so queueing an episode twice adds it once. Returns (episode
    folder name, store id) of each."""
    from tap_core.data.episode import read_episode
    from tap_core.video import write_mp4

    out = []
    for path in episode_dirs:
        path = Path(path)
        try:
            rel = str(path.resolve().relative_to(Path(media_root).resolve()))
        except ValueError:
            raise LabelStoreError(f"episode {path} lies outside {media_root}; import the "
                                  "dataset into the workspace first") from None
        digest = hashlib.sha256(f"{rel}|{(path / 'meta.json').read_text()}".encode())
        uid = f"episode-{digest.hexdigest()[:28]}"
        known = store.episode_by_uid(uid)
        if known is not None:
            out.append((path.name, known))
            continue
        ep = read_episode(path)
        lerobot = ep.meta.get("lerobot") or {}
        video = write_mp4(Path(dest) / f"{path.name}-{uid[8:16]}.mp4", np.asarray(ep.frames),
                          fps=ep.control_hz)
        out.append((path.name, store.add_episode(
            uid=uid, source="import", model=str(lerobot.get("robot_type") or "imported"),
            task=ep.task, instruction=ep.instruction, steps=ep.num_steps,
            success=ep.meta.get("success"),  # None (unknown) unless the dataset said
            video=str(video.resolve().relative_to(Path(media_root).resolve())),
            extras={"episode_dir": rel, "dataset": path.parent.parent.name,
                    "lerobot_episode_index": lerobot.get("episode_index")})))
    return out
