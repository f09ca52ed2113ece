"""An uploaded LeRobot dataset zip: unpacked only when every member stays inside its folder."""

from __future__ import annotations

import io
import stat
import zipfile

import numpy as np
import pytest

from tap_core.data.lerobot import export_lerobot, import_lerobot, unpack_dataset_zip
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
    assert folder == tmp_path / "incoming" / "bot_upload" / "bot"
    assert len(import_lerobot(folder, tmp_path / "datasets" / "bot")) == 1
    with pytest.raises(DataError, match="exists already"):
        unpack_dataset_zip(buf.getvalue(), tmp_path / "incoming", "bot_upload")


@pytest.mark.parametrize("members, links, match", [
    ({"../evil/meta/info.json": b"{}"}, (), "leaves the dataset folder"),
    ({"/etc/meta/info.json": b"{}"}, (), "leaves the dataset folder"),
    ({"d/meta/info.json": b"{}", "d/x": b"/etc/passwd"}, ("d/x",), "is a link"),
    ({"a/meta/info.json": b"{}", "b/meta/info.json": b"{}"}, (), "holds 2 meta/info.json"),
    ({"d/readme.txt": b"x"}, (), "holds 0 meta/info.json"),
])
def test_a_zip_that_would_leave_its_folder_writes_nothing(tmp_path, members, links,
                                                          match) -> None:
    with pytest.raises(DataError, match=match):
        unpack_dataset_zip(_zip(members, links), tmp_path / "incoming", "up")
    assert not (tmp_path / "incoming").exists() and not (tmp_path / "evil").exists()


def test_a_zip_bomb_and_a_bad_name_are_refused(tmp_path, monkeypatch) -> None:
    from tap_core.data.lerobot import upload

    monkeypatch.setattr(upload, "ZIP_MAX_BYTES", 10)
    with pytest.raises(DataError, match="unpacks to more than"):
        unpack_dataset_zip(_zip({"d/meta/info.json": b"x" * 100}), tmp_path, "up")
    with pytest.raises(DataError, match="letters, digits"):
        unpack_dataset_zip(_zip({"d/meta/info.json": b"{}"}), tmp_path, "../up")
    with pytest.raises(DataError, match="not a readable zip"):
        unpack_dataset_zip(b"not a zip", tmp_path, "up")
