"""An uploaded zip of one LeRobot dataset, checked member by member before it is unpacked."""

from __future__ import annotations

import io
import os
import re
import shutil
import stat
import tempfile
import zipfile
import zlib
from pathlib import Path, PurePosixPath

from tap_core.data.lerobot.format import load_info
from tap_core.errors import DataError

ZIP_MAX_BYTES = 4 * 2**30  # what an uploaded dataset zip may unpack to
ZIP_MAX_MEMBERS = 100_000


def unpack_dataset_zip(data: bytes, dest: str | os.PathLike, name: str) -> Path:
    """An uploaded zip of one LeRobot v3.0 dataset, unpacked into `dest/<name>` (refused when
    that exists); returns that folder, which holds meta/info.json (a zip of a folder unpacks
    the folder's contents: `dest/<name>/meta/info.json`, not `dest/<name>/<folder>/meta`).

    Every member is checked before anything is written: no absolute path, no `..`, no link,
    no encryption, a compression zipfile reads, at most ZIP_MAX_MEMBERS members and
    ZIP_MAX_BYTES unpacked, exactly one meta/info.json, every member inside its folder
    (macOS's __MACOSX/ is left out). The unpack is one transaction: members go to a hidden
    staging folder, info.json must read as a LeRobot v3.0 one, and only then is the folder
    renamed into place; a corrupt member (CRC, lying size) leaves nothing behind."""
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}", name):
        raise DataError(f"dataset name {name!r}: letters, digits, '_', '-' and '.' only")
    target = Path(dest) / name
    if target.exists():
        raise DataError(f"incoming/{name} exists already; remove it or upload under another "
                        "name")
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        members = archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        raise DataError(f"{name}: not a readable zip ({err})") from err
    base = _the_info_json(members, name).parent.parent
    Path(dest).mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".unpack-{name}-", dir=dest))
    try:
        for m in members:
            rel = PurePosixPath(m.filename).relative_to(base)
            out = staging.joinpath(*rel.parts)
            if m.is_dir():
                out.mkdir(parents=True, exist_ok=True)
                continue
            out.parent.mkdir(parents=True, exist_ok=True)
            with archive.open(m) as src, open(out, "wb") as dst:
                shutil.copyfileobj(src, dst)
        load_info(staging)  # a LeRobot v3.0 info.json, read within its bounds
        staging.rename(target)
    except DataError as err:
        shutil.rmtree(staging, ignore_errors=True)
        shown = str(err).replace(str(staging), f"incoming/{name}")
        raise DataError(f"{name}: {shown}; nothing was unpacked") from None
    except (zipfile.BadZipFile, RuntimeError, NotImplementedError, EOFError, OSError,
            ValueError, zlib.error) as err:
        shutil.rmtree(staging, ignore_errors=True)
        raise DataError(f"{name}: a member cannot be unpacked ({type(err).__name__}: "
                        f"{str(err)[:160]}); nothing was unpacked") from err
    return target


def _the_info_json(members: list[zipfile.ZipInfo], name: str) -> PurePosixPath:
    """The one meta/info.json among `members`, once every member is checked; members outside
    its dataset folder but macOS's __MACOSX/ are refused, and __MACOSX/ is dropped."""
    if len(members) > ZIP_MAX_MEMBERS:
        raise DataError(f"{name}: {len(members)} members, more than {ZIP_MAX_MEMBERS}")
    if sum(m.file_size for m in members) > ZIP_MAX_BYTES:
        raise DataError(f"{name}: unpacks to more than {ZIP_MAX_BYTES / 2**30:.0f} GiB")
    for m in members:
        path = PurePosixPath(m.filename)
        if path.is_absolute() or ".." in path.parts or "\\" in m.filename or ":" in m.filename:
            raise DataError(f"{name}: member {m.filename!r} leaves the dataset folder")
        if stat.S_ISLNK(m.external_attr >> 16):
            raise DataError(f"{name}: member {m.filename!r} is a link; links are not unpacked")
        if m.flag_bits & 0x1:
            raise DataError(f"{name}: member {m.filename!r} is encrypted; upload a plain zip")
        if m.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2,
                                   zipfile.ZIP_LZMA):
            raise DataError(f"{name}: member {m.filename!r} uses compression method "
                            f"{m.compress_type}, which cannot be read; zip with deflate")
    members[:] = [m for m in members if PurePosixPath(m.filename).parts[:1] != ("__MACOSX",)]
    infos = [PurePosixPath(m.filename) for m in members
             if PurePosixPath(m.filename).parts[-2:] == ("meta", "info.json")]
    if len(infos) != 1:
        raise DataError(f"{name}: holds {len(infos)} meta/info.json files; upload one LeRobot "
                        "v3.0 dataset per zip")
    base = infos[0].parent.parent
    outside = [m.filename for m in members if not PurePosixPath(m.filename).is_relative_to(base)
               or PurePosixPath(m.filename) == base]
    if outside:
        raise DataError(f"{name}: member {outside[0]!r} lies outside the dataset folder "
                        f"{str(base) if base.parts else '(the top)'}/")
    return infos[0]
