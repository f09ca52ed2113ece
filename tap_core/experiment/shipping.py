"""Files through Ray's object store, for a cluster whose nodes share no folder.

`tap experiment --ray ADDRESS` without `--shared-dir`: the driver's experiment folder is the
only copy of the data, checkpoints and eval media. A task's inputs (dataset folders, the
checkpoint it starts from or evaluates) travel as tar bytes put once in the object store; a
node unpacks each into a cache of its own (`node_dir`, by content key), so tasks on one node
share it. A task's outputs (a training run's folder, a trial's trace and video) come back as
tar bytes or file bytes in its return value and are unpacked on the driver, inside the folder
they belong to. Each shipment is bounded (`limit_bytes`, `TAP_SHIP_LIMIT_MB`): a larger one is
refused with ShipLimitError, naming `--shared-dir` as the way out. A tar read here is
untrusted: only plain files and folders, each inside its destination."""

from __future__ import annotations

import hashlib
import io
import os
import shutil
import tarfile
import tempfile
import uuid
from collections.abc import Callable, Iterable
from pathlib import Path

from tap_core.errors import ConfigError

LIMIT_ENV = "TAP_SHIP_LIMIT_MB"  # the most one shipment may hold, in MB
DEFAULT_LIMIT_MB = 2048.0
SCRATCH_ENV = "TAP_RAY_SCRATCH"  # where a node keeps shipped files (default: the temp folder)


class ShipLimitError(ConfigError):
    """A shipment larger than the object store may carry (`limit_bytes`)."""


def limit_bytes() -> int:
    """The most bytes one shipment may hold: TAP_SHIP_LIMIT_MB (default 2048) MB."""
    raw = os.environ.get(LIMIT_ENV, "")
    try:
        mb = float(raw) if raw else DEFAULT_LIMIT_MB
    except ValueError:
        raise ConfigError(f"{LIMIT_ENV}={raw!r}: give a number of MB") from None
    if not mb > 0:
        raise ConfigError(f"{LIMIT_ENV}={raw!r}: give a number of MB above 0")
    return int(mb * 1024 ** 2)


def check_size(nbytes: int, what: str) -> None:
    """Refuse a shipment of `nbytes` over the limit, by name."""
    limit = limit_bytes()
    if nbytes > limit:
        raise ShipLimitError(
            f"{what} is {nbytes / 1024 ** 2:.1f} MB, over the {limit / 1024 ** 2:g} MB one "
            f"shipment through Ray's object store may hold ({LIMIT_ENV}): give --shared-dir, a "
            "folder every node mounts, or raise the limit")


def _files(folder: Path, names: Iterable[str] | None) -> list[Path]:
    """The plain files of `folder` (recursively), or those of `names` (relative) that exist."""
    if names is None:
        return sorted(p for p in folder.rglob("*") if p.is_file() and not p.is_symlink())
    return [folder / n for n in names if (folder / n).is_file()]


def pack(folder: str | Path, what: str, names: Iterable[str] | None = None,
         rewrite: dict[str, str] | None = None) -> bytes:
    """The files of `folder` (all, or `names`) as tar bytes, paths relative to it; in .json
    and .jsonl files each key of `rewrite` (a path) is replaced by its value (the path the
    receiver knows the folder by). Refused over the limit (ShipLimitError, `what` named)."""
    folder = Path(folder)
    files = _files(folder, names) if folder.is_dir() else []
    check_size(sum(p.stat().st_size for p in files), what)
    order = sorted(rewrite or {}, key=len, reverse=True)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for path in files:
            data = path.read_bytes()
            if order and path.suffix in (".json", ".jsonl"):
                text = data.decode()
                for old in order:
                    text = text.replace(old, rewrite[old])
                data = text.encode()
            info = tarfile.TarInfo(path.relative_to(folder).as_posix())
            info.size, info.mtime = len(data), int(path.stat().st_mtime)
            tar.addfile(info, io.BytesIO(data))
    check_size(buf.tell(), what)
    return buf.getvalue()


def unpack(data: bytes, dest: str | Path, keep: Callable[[str], bool] | None = None) -> list[str]:
    """Unpack tar bytes into `dest` (the members `keep` accepts, judged before any is
    written); returns their names. Each folder's meta.json is written after its other files
    (an episode counts as complete once its meta.json is there). A link, device, absolute
    path or `..` member is refused (ConfigError): the bytes came from another machine."""
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    root = dest.resolve()
    names = []
    with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
        members = tar.getmembers()
        for m in members:
            target = (root / m.name).resolve()
            if not (m.isfile() or m.isdir()) or (target != root and root not in target.parents):
                raise ConfigError(f"a shipped file {m.name!r} is not a plain file inside "
                                  f"{dest}: nothing of it was unpacked")
        kept = [m for m in members if m.isfile() and (keep is None or keep(m.name))]
        kept.sort(key=lambda m: (Path(m.name).parent.as_posix(), m.name.endswith("meta.json"),
                                 m.name))
        for m in kept:
            target = root / m.name
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex[:8]}.part")
            with tar.extractfile(m) as src, open(tmp, "wb") as out:
                shutil.copyfileobj(src, out)
            os.replace(tmp, target)  # a reader never sees half a file
            names.append(m.name)
    return names


def write_files(files: dict[str, bytes], dest: str | Path) -> list[Path]:
    """File bytes keyed by relative path (a trial's trace and video) into `dest`, each
    inside it (ConfigError otherwise); returns the paths written."""
    root = Path(dest).resolve()
    written = []
    for rel, data in files.items():
        target = (root / rel).resolve()
        if Path(rel).is_absolute() or root not in target.parents:
            raise ConfigError(f"a shipped file {rel!r} is not inside {dest}: not written")
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.part")
        tmp.write_bytes(data)
        os.replace(tmp, target)
        written.append(target)
    return written


def read_files(folder: Path, what: str) -> dict[str, bytes]:
    """Every file under `folder` as bytes keyed by its path relative to `folder`'s parent;
    refused over the limit."""
    files = _files(folder, None)
    check_size(sum(p.stat().st_size for p in files), what)
    return {p.relative_to(folder.parent).as_posix(): p.read_bytes() for p in files}


def content_key(folder: str | Path, names: Iterable[str] | None = None) -> str:
    """A key of `folder`'s files as they are now (path, names, sizes, mtimes): the name of its
    unpacked copy in a node's cache."""
    folder = Path(folder)
    h = hashlib.sha256(str(folder.resolve()).encode())
    for p in _files(folder, names) if folder.is_dir() else []:
        st = p.stat()
        h.update(f"{p.relative_to(folder)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:20]


def node_dir(node_id: str) -> Path:
    """This node's folder for shipped files (TAP_RAY_SCRATCH, else the temp folder's
    tap-ray/<node id>): every node of a one-machine test cluster keeps its own."""
    base = Path(os.environ.get(SCRATCH_ENV) or Path(tempfile.gettempdir()) / "tap-ray")
    return base / node_id[:16]


def cached(node: Path, key: str, fetch: Callable[[], bytes]) -> Path:
    """The unpacked copy of shipment `key` in this node's cache, unpacking `fetch()` the first
    time (into a temporary folder, then renamed: two tasks of one node may race)."""
    final = node / "cache" / key
    if final.is_dir():
        return final
    tmp = node / "cache" / f".{key}.{uuid.uuid4().hex[:8]}"
    unpack(fetch(), tmp)
    try:
        os.rename(tmp, final)
    except OSError:  # another task of this node unpacked it first
        shutil.rmtree(tmp, ignore_errors=True)
    return final
