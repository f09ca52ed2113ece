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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tap_core.errors import LabelStoreError
from tap_core.store import EPISODE_FIELDS, SCHEMA_VERSION, LabelStore, now_iso

FORMAT = "tap-labels"
MATCH_FIELDS = ("source", "model", "checkpoint", "task", "scenario", "seed", "trial", "video")
EPISODE_EXPORT = (
    "uid",
    "source",
    *(f for f in EPISODE_FIELDS if f not in ("uid", "source", "created_at")),
    "created_at",
)
LABEL_EXPORT = (
    "uid",
    "annotator",
    "role",
    "kind",
    "category",
    "subtype",
    "onset_frame",
    "confidence",
    "note",
    "created_at",
)
LABEL_FIELDS_CSV = ("category", "subtype", "onset_frame", "confidence", "note", "created_at", "uid")
VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov")


@dataclass
class MergeReport:
    """What an import added and what it recognised as already stored."""

    episodes_added: int = 0
    episodes_matched: int = 0
    labels_added: int = 0
    labels_skipped: int = 0  # already present (same uid or same current label)


def _latest(labels: list[dict[str, Any]]) -> dict[str, Any]:
    by_annotator: dict[str, dict[str, Any]] = {}
    adjudicated = None
    for lab in labels:
        if lab["role"] == "adjudicator":
            if adjudicated is None or lab["created_at"] >= adjudicated["created_at"]:
                adjudicated = lab
        else:
            by_annotator[lab["annotator"]] = lab
    return {"labels": by_annotator, "adjudicated": adjudicated}


def export_records(store: LabelStore) -> list[dict[str, Any]]:
    """Per episode: its fields, the latest label of each annotator, the adjudicated label and
    the full history (labels and undos, oldest first)."""
    current: dict[int, list[dict[str, Any]]] = {}
    for lab in store.labels():
        current.setdefault(lab.episode_id, []).append(_label_dict(lab.to_dict()))
    history: dict[int, list[dict[str, Any]]] = {}
    for lab in store.all_history():
        history.setdefault(lab.episode_id, []).append(_label_dict(lab.to_dict()))
    records = []
    for ep in store.episodes():
        rec = {k: ep[k] for k in EPISODE_EXPORT}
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


def export_csv(store: LabelStore) -> str:
    """One row per episode: its fields, `<annotator>.<field>` columns with each annotator's
    latest label, and `adjudicated.<field>` columns (plus adjudicated.by)."""
    records = export_records(store)
    annotators = sorted({a for r in records for a in r["labels"]})
    header = [k for k in EPISODE_EXPORT if k not in ("suggestion", "extras")]
    header += ["suggestion.category", "suggestion.subtype", "suggestion.evidence", "extras"]
    header += [f"{a}.{f}" for a in annotators for f in LABEL_FIELDS_CSV]
    header += [f"adjudicated.{f}" for f in LABEL_FIELDS_CSV] + ["adjudicated.by"]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=header)
    writer.writeheader()
    for r in records:
        row = {k: r[k] for k in EPISODE_EXPORT if k not in ("suggestion", "extras")}
        sugg = r["suggestion"] or {}
        for f in ("category", "subtype", "evidence"):
            row[f"suggestion.{f}"] = sugg.get(f)
        row["extras"] = json.dumps(r["extras"])
        for a, lab in r["labels"].items():
            row.update({f"{a}.{f}": lab[f] for f in LABEL_FIELDS_CSV})
        if r["adjudicated"]:
            row.update({f"adjudicated.{f}": r["adjudicated"][f] for f in LABEL_FIELDS_CSV})
            row["adjudicated.by"] = r["adjudicated"]["annotator"]
        writer.writerow(row)
    return buf.getvalue()


def import_labels(store: LabelStore, text: str, kind: str | None = None) -> MergeReport:
    """Merge an exported JSON or CSV document (`kind` "json"/"csv", guessed when None)."""
    kind = kind or ("json" if text.lstrip().startswith("{") else "csv")
    if kind == "json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as err:
            raise LabelStoreError(f"label file is not valid JSON: {err}") from err
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise LabelStoreError(f"JSON is not a {FORMAT!r} export (no format: {FORMAT!r} key)")
        if int(doc.get("schema_version", 0)) > SCHEMA_VERSION:
            raise LabelStoreError(
                f"label file has schema version {doc['schema_version']}, newer than "
                f"{SCHEMA_VERSION}; upgrade tap-workbench to import it"
            )
        records = doc.get("episodes", [])
    elif kind == "csv":
        records = _records_from_csv(text)
    else:
        raise LabelStoreError(f"label file kind {kind!r} is not json or csv")
    report = MergeReport()
    for rec in records:
        _merge_record(store, rec, report)
    return report


def _records_from_csv(text: str) -> list[dict[str, Any]]:
    reader = csv.DictReader(io.StringIO(text))
    if not reader.fieldnames or "uid" not in reader.fieldnames:
        raise LabelStoreError("CSV has no 'uid' column; is it a `tap labels export` CSV?")
    records = []
    for row in reader:
        rec = {k: _cell(row.get(k)) for k in EPISODE_EXPORT if k not in ("suggestion", "extras")}
        for k in ("seed", "trial", "steps"):
            rec[k] = None if rec[k] is None else int(rec[k])
        for k in ("success", "partial"):
            rec[k] = None if rec[k] is None else rec[k] in ("True", "true", "1")
        sugg = {f: _cell(row.get(f"suggestion.{f}")) for f in ("category", "subtype", "evidence")}
        rec["suggestion"] = sugg if sugg["category"] else None
        rec["extras"] = json.loads(row.get("extras") or "{}")
        labels = []
        prefixes = {c.rsplit(".", 1)[0] for c in row if c and c.endswith(".category")}
        for p in sorted(prefixes - {"suggestion"}):
            lab = {f: _cell(row.get(f"{p}.{f}")) for f in LABEL_FIELDS_CSV}
            if not lab["category"]:
                continue
            is_adj = p == "adjudicated"
            lab.update(
                annotator=row.get("adjudicated.by") if is_adj else p,
                role="adjudicator" if is_adj else "annotator",
                kind="label",
            )
            lab["onset_frame"] = None if lab["onset_frame"] is None else int(lab["onset_frame"])
            lab["confidence"] = None if lab["confidence"] is None else float(lab["confidence"])
            labels.append(lab)
        rec["history"] = labels
        records.append(rec)
    return records


def _cell(value: str | None) -> str | None:
    return None if value is None or value == "" else value


def _match_episode(store: LabelStore, rec: dict[str, Any]) -> int | None:
    found = store.episode_by_uid(rec["uid"]) if rec.get("uid") else None
    if found is not None:
        return found
    key = tuple(rec.get(k) for k in MATCH_FIELDS)
    matches = [e["id"] for e in store.episodes() if tuple(e[k] for k in MATCH_FIELDS) == key]
    return matches[0] if len(matches) == 1 else None


def _merge_record(store: LabelStore, rec: dict[str, Any], report: MergeReport) -> None:
    ep_id = _match_episode(store, rec)
    if ep_id is None:
        ep_id = store.add_episode(**{k: rec.get(k) for k in EPISODE_EXPORT})
        report.episodes_added += 1
    else:
        report.episodes_matched += 1
    history = rec.get("history")
    if history is None:  # a hand-written file without history: take the latest labels
        history = list(rec.get("labels", {}).values()) + [rec["adjudicated"]] * bool(
            rec.get("adjudicated")
        )
    current = {(lab.annotator, lab.role): lab for lab in store.labels(ep_id)}
    for lab in history:
        if lab.get("uid"):
            added = store.insert_history(ep_id, lab)
        else:
            same = current.get((lab["annotator"], lab.get("role", "annotator")))
            added = not (
                same
                and (same.category, same.subtype, same.onset_frame)
                == (lab["category"], lab.get("subtype"), lab.get("onset_frame"))
            )
            if added:
                store.add_label(
                    ep_id,
                    lab["annotator"],
                    lab["category"],
                    lab.get("subtype"),
                    lab.get("onset_frame"),
                    lab.get("note") or "",
                    lab.get("confidence"),
                    lab.get("role", "annotator"),
                )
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
    if csv_path is None:
        return {}
    with open(csv_path, newline="") as fh:
        reader = csv.DictReader(fh)
        if not reader.fieldnames or "file" not in reader.fieldnames:
            raise LabelStoreError(f"metadata CSV {csv_path.name} needs a 'file' column")
        return {row["file"]: row for row in reader}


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
    for path in files:
        rel = str(path.relative_to(folder))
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
    success = row.get("success")
    try:
        video = str(target.resolve().relative_to(media_root.resolve()))
    except ValueError:
        video = str(target.resolve())
    return {
        "source": "import",
        "uid": uid,
        "video": video,
        "model": row.get("model") or "",
        "task": row.get("task") or "",
        "scenario": row.get("scenario") or "",
        "seed": int(row["seed"]) if row.get("seed") else None,
        "trial": int(row["trial"]) if row.get("trial") else None,
        "success": None if not success else success.strip().lower() in ("1", "true", "yes"),
        "instruction": row.get("instruction") or "",
        "extras": extras,
    }
