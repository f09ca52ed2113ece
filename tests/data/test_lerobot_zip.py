"""An uploaded LeRobot dataset zip: unpacked only when every member stays inside its folder."""

from __future__ import annotations

import io
import stat
import struct
import zipfile

import numpy as np
import pytest

from tap_core import inventory
from tap_core.data.lerobot import export_lerobot, import_lerobot, unpack_dataset_zip, upload
from tap_core.errors import DataError
from tests.conftest import square_episode


def _zip(members: dict[str, bytes], links: tuple[str, ...] = ()) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in members.items():
            info = zipfile.ZipInfo(name)
            if name in links:
                info.external_attr = (stat.S_IFLNK | 0o777) << 16
            z.writestr(info, data)
    return buf.getvalue()


def test_a_dataset_zip_unpacks_and_imports(tmp_path) -> None:
    rng = np.random.default_rng(0)
    root = export_lerobot([square_episode(rng, instruction="go", source="expert", task="sq")],
                          tmp_path / "made" / "bot", codec="h264")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for f in root.rglob("*"):
            if f.is_file():
                z.write(f, f"bot/{f.relative_to(root)}")
    folder = unpack_dataset_zip(buf.getvalue(), tmp_path / "incoming", "bot_upload")
    assert folder == tmp_path / "incoming" / "bot_upload"  # the zipped folder's contents
    assert (folder / "meta" / "info.json").is_file()
    assert len(import_lerobot(folder, tmp_path / "datasets" / "bot")) == 1
    with pytest.raises(DataError, match="exists already"):
        unpack_dataset_zip(buf.getvalue(), tmp_path / "incoming", "bot_upload")


@pytest.mark.parametrize("members, links, match", [
    ({"../evil/meta/info.json": b"{}"}, (), "leaves the dataset folder"),
    ({"/etc/meta/info.json": b"{}"}, (), "leaves the dataset folder"),
    ({"d/meta/info.json": b"{}", "d/x": b"/etc/passwd"}, ("d/x",), "is a link"),
    ({"a/meta/info.json": b"{}", "b/meta/info.json": b"{}"}, (), "holds 2 meta/info.json"),
    ({"d/readme.txt": b"x"}, (), "holds 0 meta/info.json"),
    ({"d/meta/info.json": b"{}", "e/x": b"y"}, (), "'e/x' lies outside the dataset folder d/"),
])
def test_a_zip_that_would_leave_its_folder_writes_nothing(tmp_path, members, links,
                                                          match) -> None:
    with pytest.raises(DataError, match=match):
        unpack_dataset_zip(_zip(members, links), tmp_path / "incoming", "up")
    assert not (tmp_path / "incoming").exists() and not (tmp_path / "evil").exists()


def test_a_zip_bomb_and_a_bad_name_are_refused(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(upload, "ZIP_MAX_BYTES", 10)
    with pytest.raises(DataError, match="unpacks to more than"):
        unpack_dataset_zip(_zip({"d/meta/info.json": b"x" * 100}), tmp_path, "up")
    with pytest.raises(DataError, match="letters, digits"):
        unpack_dataset_zip(_zip({"d/meta/info.json": b"{}"}), tmp_path, "../up")
    with pytest.raises(DataError, match="not a readable zip"):
        unpack_dataset_zip(b"not a zip", tmp_path, "up")


def _info_json(tmp_path) -> bytes:
    rng = np.random.default_rng(0)
    root = export_lerobot([square_episode(rng, instruction="go", source="expert", task="sq")],
                          tmp_path / "made" / "bot", codec="h264")
    return (root / "meta" / "info.json").read_bytes()


def _central(data: bytes, member: str) -> int:
    """Offset of `member`'s central-directory header in a zip."""
    at = data.find(b"PK\x01\x02")
    while at >= 0:
        n = struct.unpack_from("<H", data, at + 28)[0]
        if data[at + 46:at + 46 + n] == member.encode():
            return at
        at = data.find(b"PK\x01\x02", at + 4)
    raise AssertionError(member)


def _corrupt(how: str, info: bytes) -> bytes:
    """A zip of info.json and one stored member, broken as `how` says."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        z.writestr("d/meta/info.json", info)
        z.writestr("d/data.bin", b"A" * 4096)
    data = bytearray(buf.getvalue())
    central = _central(bytes(data), "d/data.bin")
    local = struct.unpack_from("<I", data, central + 42)[0]
    if how == "crc":
        start = data.find(b"A" * 4096)
        data[start:start + 4096] = b"B" * 4096
    elif how == "encrypted":
        for at in (local + 6, central + 8):
            struct.pack_into("<H", data, at, struct.unpack_from("<H", data, at)[0] | 1)
    elif how == "method":
        for at in (local + 8, central + 10):
            struct.pack_into("<H", data, at, 99)
    elif how == "size":
        for at in (local + 22, central + 24):
            struct.pack_into("<I", data, at, 10)
    return bytes(data)


@pytest.mark.parametrize("how, match", [
    ("crc", "cannot be unpacked .*CRC"), ("encrypted", "is encrypted"),
    ("method", "compression method 99"), ("size", "cannot be unpacked")])
def test_a_corrupt_zip_is_a_named_error_and_leaves_nothing(tmp_path, how, match) -> None:
    incoming = tmp_path / "incoming"
    with pytest.raises(DataError, match=match):
        unpack_dataset_zip(_corrupt(how, _info_json(tmp_path)), incoming, "up")
    assert not incoming.exists() or list(incoming.iterdir()) == []  # no half-unpacked folder


def test_a_deeply_nested_info_json_is_refused_and_breaks_no_listing(tmp_path) -> None:
    """`[` x 100,000 passes every member check; it must not unpack, and one left in the
    workspace by hand must not break the Workspace page's listing of datasets."""
    deep = b"[" * 100_000
    with pytest.raises(DataError, match="not valid JSON.*; nothing was unpacked"):
        unpack_dataset_zip(_zip({"d/meta/info.json": deep}), tmp_path / "incoming", "up")
    assert list((tmp_path / "incoming").iterdir()) == []
    (tmp_path / "incoming" / "hand" / "meta").mkdir(parents=True)
    (tmp_path / "incoming" / "hand" / "meta" / "info.json").write_bytes(deep)
    assert inventory.lerobot_datasets(tmp_path) == []


def test_a_macos_zip_unpacks_without_its_resource_folder(tmp_path) -> None:
    info = _info_json(tmp_path)
    folder = unpack_dataset_zip(_zip({"d/meta/info.json": info, "__MACOSX/d/._x": b"junk"}),
                                tmp_path / "incoming", "up")
    assert sorted(p.name for p in folder.rglob("*")) == ["info.json", "meta"]
