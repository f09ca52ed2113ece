"""The workspace: a folder the app and CLI write into (default ./workspace,
`TAP_WORKSPACE` selects another), seeded from fixtures/ so that nothing written lands in
fixtures/, and kept up to date with fixtures/ where the user has not changed a copy."""

from __future__ import annotations

import contextlib
import fcntl
import filecmp
import hashlib
import json
import os
import shutil
import tempfile
import threading
from pathlib import Path

from tap_core.errors import TapError

REPO_ROOT = Path(__file__).resolve().parents[1]
FIXTURES = REPO_ROOT / "fixtures"


MARKER = ".seeded"  # the manifest of what was copied from fixtures/ (JSON)
_LOCK_FILE = ".seeding.lock"
_SYNCED: set[tuple[Path, Path]] = set()  # (workspace, fixtures) brought up to date this process
_THREAD_LOCK = threading.Lock()


MAX_NAME = 255  # characters in one folder or file name (the file systems' limit)


def workspace_path() -> Path:
    """Where the workspace folder is (`TAP_WORKSPACE`, default `workspace/`), touching nothing."""
    return Path(os.environ.get("TAP_WORKSPACE", REPO_ROOT / "workspace")).resolve()


def workspace_dir() -> Path:
    """The workspace folder, created on first use and seeded from fixtures/ once per process
    (`seed_workspace`)."""
    root = workspace_path()
    key = (root, FIXTURES)
    if key not in _SYNCED:
        seed_workspace(root)
        _SYNCED.add(key)
    return root


def seed_workspace(root: Path) -> None:
    """Bring the workspace's copies of fixtures/ up to date without touching the user's work.
    The manifest (MARKER) records, per fixture file, its (size, mtime) and its copy's when
    copied. A fixture file the manifest lacks is copied if the workspace has no file there; a
    file already there is recorded only if it equals the fixture. A recorded copy is replaced
    by a newer fixture only while it is untouched (its size and mtime as copied), and never if
    it is a store (*.db, whose write-ahead log may hold labels); a recorded copy the user
    deleted stays deleted. Each file lands in one step, and seeders are serialised by a lock
    file, so another process never sees half a file. A seeded workspace that cannot be
    written (a read-only mount) is used as it is."""
    root.mkdir(parents=True, exist_ok=True)
    try:
        lock_file = (root / _LOCK_FILE).open("a")
    except OSError:
        if (root / MARKER).is_file():
            return
        raise
    with _THREAD_LOCK, lock_file as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        before = _read_manifest(root / MARKER)
        after = {}
        for rel, src in _fixture_files():
            entry = _seed_file(src, root / rel, before.get(rel))
            if entry is not None:
                after[rel] = entry
        if after != before or not (root / MARKER).is_file():
            _write_manifest(root, after)


def mark_seeded(root: Path) -> None:
    """Record every fixture file as seeded and since deleted, so `seed_workspace` copies none
    of them into `root` (a workspace built by hand, as the tests build theirs)."""
    root.mkdir(parents=True, exist_ok=True)
    _write_manifest(root, {rel: [*_stat(src), None, None] for rel, src in _fixture_files()})


def _fixture_files() -> list[tuple[str, Path]]:
    """Every file of fixtures/ (links left out) as (path relative to it, path)."""
    files = sorted(FIXTURES.rglob("*")) if FIXTURES.is_dir() else []
    return [(p.relative_to(FIXTURES).as_posix(), p) for p in files
            if p.is_file() and not p.is_symlink()]


def _write_manifest(root: Path, files: dict[str, list]) -> None:
    data = json.dumps({"format": 2, "files": files})
    _land(root / MARKER, lambda tmp: Path(tmp).write_text(data))


def _seed_file(src: Path, dst: Path, entry: list | None) -> list | None:
    """One fixture file's step of `seed_workspace`: its manifest entry afterwards (None:
    not recorded)."""
    fixture = _stat(src)
    if entry is None:
        if not os.path.lexists(dst):
            _land(dst, lambda tmp: shutil.copy2(src, tmp), replace=False)
        elif not (dst.is_file() and filecmp.cmp(src, dst, shallow=False)):
            return None  # the user's own file under a fixture's name: never touched
        return [*fixture, *_stat(dst)]
    if not os.path.lexists(dst) or list(_stat(dst)) != entry[2:]:
        return entry  # deleted or changed by the user: left as it is
    if list(fixture) != entry[:2] and dst.suffix != ".db":
        _land(dst, lambda tmp: shutil.copy2(src, tmp))
        return [*fixture, *_stat(dst)]
    return entry


def _stat(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_size, st.st_mtime_ns


def _read_manifest(path: Path) -> dict[str, list]:
    """The manifest's files; {} for none, for the one-line marker of older versions, or for a
    malformed one (then every file is judged afresh, which only ever adds or records)."""
    try:
        data = json.loads(path.read_text())
        files = data["files"]
    except (OSError, ValueError, TypeError, KeyError):
        return {}
    if not isinstance(files, dict):
        return {}
    return {k: v for k, v in files.items() if isinstance(k, str) and isinstance(v, list)
            and len(v) == 4 and all(x is None or type(x) is int for x in v)}


def _land(dst: Path, fill, *, replace: bool = True) -> None:
    """Write `dst` through a temporary file beside it (`fill(tmp)` writes that), moved into
    place in one step; replace=False keeps an existing `dst`."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".seeding-{dst.name}-", dir=dst.parent)
    os.close(fd)
    try:
        fill(tmp)
        if replace:
            os.replace(tmp, dst)
        else:
            with contextlib.suppress(FileExistsError):
                os.link(tmp, dst)
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)


def resolve_in_workspace(user_path: str | os.PathLike, root: Path | None = None) -> Path:
    """Resolve a path typed by a user inside the workspace; refuse anything outside it, and a
    path no file system holds (a NUL, a name longer than 255 characters), by name."""
    root = (root or workspace_dir()).resolve()
    text = os.fspath(user_path)
    if "\x00" in text:
        raise TapError(f"path {text[:80]!r} holds a NUL character")
    if any(len(part) > MAX_NAME for part in Path(text).parts):
        raise TapError(f"path {text[:80]!r}...: a folder or file name in it is longer than "
                       f"{MAX_NAME} characters")
    path = Path(text)
    path = (path if path.is_absolute() else root / path).resolve()
    if path != root and root not in path.parents:
        raise TapError(f"path {text[:200]!r} lies outside the workspace")
    return path


def default_db_url(root: Path | None = None) -> str:
    """SQLAlchemy URL of the workspace's results / label store."""
    return f"sqlite:///{(root or workspace_dir()) / 'results.db'}"


def file_sha256(path: Path) -> str:
    """The SHA-256 hex digest of a file's bytes, read a megabyte at a time (a checkpoint's
    weights, an imported video)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()
