"""An uploaded zip of one LeRobot dataset, checked member by member before it is unpacked."""

from __future__ import annotations

import io
import os
import re
import shutil
import stat
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING

from tap_core.errors import DataError

if TYPE_CHECKING:
    import zipfile

ZIP_MAX_BYTES = 4 * 2**30  # what an uploaded dataset zip may unpack to
ZIP_MAX_MEMBERS = 100_000


def unpack_dataset_zip(data: bytes, dest: str | os.PathLike, name: str) -> Path:
    """An uploaded zip of one LeRobot v3.0 dataset, unpacked into `dest/<name>` (refused when
    that exists); returns the dataset folder (the one holding meta/info.json). Every member is
    checked before anything is written: no absolute path, no `..`, no link, at most
    ZIP_MAX_MEMBERS members and ZIP_MAX_BYTES unpacked, exactly one meta/info.json."""
    import zipfile

    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}", name):
        raise DataError(f"dataset name {name!r}: letters, digits, '_', '-' and '.' only")
    target = Path(dest) / name
    if target.exists():
        raise DataError(f"{target} exists already; remove it or upload under another name")
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        members = archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as err:
        raise DataError(f"{name}: not a readable zip ({err})") from err
    info = _the_info_json(members, name)
    try:
        target.mkdir(parents=True)
        archive.extractall(target)
    except OSError as err:
        shutil.rmtree(target, ignore_errors=True)
        raise DataError(f"{name}: cannot unpack into {target} ({err})") from err
    return target.joinpath(*info.parts[:-2])


def _the_info_json(members: list[zipfile.ZipInfo], name: str) -> PurePosixPath:
    """The one meta/info.json among `members`, once every member is checked."""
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
    infos = [PurePosixPath(m.filename) for m in members
             if PurePosixPath(m.filename).parts[-2:] == ("meta", "info.json")]
    if len(infos) != 1:
        raise DataError(f"{name}: holds {len(infos)} meta/info.json files; upload one LeRobot "
                        "v3.0 dataset per zip")
    return infos[0]
