"""The one validator of imported records: every field of an untrusted label file (an
exported JSON or CSV from another annotator) typed and checked, so that every value the store
would refuse is refused here, by the file's record and field."""

from __future__ import annotations

from pathlib import PurePosixPath, PureWindowsPath
from typing import Any

from tap_core.errors import LabelStoreError
from tap_core.failures.label_export import SPECIAL
from tap_core.jsontypes import is_int
from tap_core.store import (
    NOTE_MAX,
    ROLES,
    SOURCES,
    TEXT_MAX,
    check_annotator,
    check_note,
    check_time,
)
from tap_core.taxonomy import validate

MAX_DEPTH = 16  # how deeply an imported record's suggestion or extras may nest
_MAX_INT = 2**63 - 1
_TEXT_FIELDS = ("model", "checkpoint", "task", "scenario", "instruction")


def cell_value(value: str | None) -> str | None:
    """A CSV cell as a value: None where it is empty or absent."""
    return None if value is None or value == "" else value


def checked_record(rec: Any, where: str) -> dict[str, Any]:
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
        out[key] = checked_whole(rec.get(key), where, key)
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
           "onset_frame": checked_whole(lab.get("onset_frame"), where, at("onset_frame")),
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


def checked_whole(value: Any, where: str, key: str) -> int | None:
    """A whole number (or its text) within 64 bits; LabelStoreError naming the field."""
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
