"""Video import: a folder of MP4s (a real robot's, say) with an optional metadata CSV, each
video a failure episode of the store (source "import"); files that are corrupt, empty or not
video are listed with the reason and skipped."""

from __future__ import annotations

import csv
import io
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import imageio.v3 as iio
import imageio_ffmpeg

from tap_core.errors import LabelStoreError
from tap_core.failures.label_checks import cell_value, checked_whole
from tap_core.store import LabelStore
from tap_core.video import write_mp4
from tap_core.workspace import file_sha256

VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov")


@dataclass
class VideoImportReport:
    """Imported videos (path, episode id) and skipped files (path, reason)."""

    imported: list[tuple[str, int]] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)


def probe_video(path: Path) -> tuple[dict[str, Any] | None, str]:
    """(ffmpeg metadata, "") for a readable video with at least one frame, else (None, reason)."""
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
        digest = file_sha256(path)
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


def _copy_h264(src: Path, target: Path, info: dict[str, Any]) -> Path:
    target.parent.mkdir(parents=True, exist_ok=True)
    if str(info.get("codec", "")).startswith("h264"):
        shutil.copy2(src, target)
        return target
    return write_mp4(target, iio.imread(src), fps=float(info.get("fps") or 5))


def _video_fields(row: dict[str, str], where: str) -> dict[str, Any]:
    """seed, trial and success of a metadata row, typed; LabelStoreError naming the field."""
    out: dict[str, Any] = {}
    for key in ("seed", "trial"):
        out[key] = checked_whole(cell_value((row.get(key) or "").strip()), where, key)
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
