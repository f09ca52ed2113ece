"""The workspace: seeded from fixtures/, also when two callers seed it at once; kept up to
date with fixtures/ where the user changed nothing; user paths confined to it."""

from __future__ import annotations

import hashlib
import os
import threading

import pytest

from tap_core import workspace
from tap_core.errors import TapError


@pytest.fixture()
def fixtures(tmp_path, monkeypatch):
    """A small fixtures/ tree standing in for the committed one."""
    src = tmp_path / "fixtures"
    (src / "checkpoints" / "deep").mkdir(parents=True)
    for i in range(40):
        (src / "checkpoints" / "deep" / f"f{i}.bin").write_bytes(bytes([i]) * 20_000)
    (src / "results.db").write_bytes(b"db" * 50_000)
    monkeypatch.setattr(workspace, "FIXTURES", src)
    return src


def listing(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in (workspace.MARKER, ".seeding.lock")}


def test_seeding_copies_fixtures_once_and_keeps_what_the_user_wrote(fixtures, tmp_path,
                                                                    monkeypatch):
    monkeypatch.setenv("TAP_WORKSPACE", str(tmp_path / "ws"))
    root = workspace.workspace_dir()
    assert listing(root) == listing(fixtures)
    (root / "results.db").write_bytes(b"labels")
    (root / workspace.MARKER).unlink()  # even a re-seed without its manifest copies only
    workspace.seed_workspace(root)     # what is missing
    assert (root / "results.db").read_bytes() == b"labels"
    assert not [p for p in root.iterdir() if p.name.startswith(".seeding-")]


def test_a_seeded_workspace_follows_fixtures_where_the_user_changed_nothing(fixtures, tmp_path):
    root = tmp_path / "ws"
    workspace.seed_workspace(root)
    deep = "checkpoints/deep"
    (root / deep / "f1.bin").write_bytes(b"mine")  # the user's edit
    (root / deep / "f2.bin").unlink()              # the user's deletion
    (fixtures / "comparisons" / "new").mkdir(parents=True)
    (fixtures / "comparisons" / "new" / "seeds.csv").write_text("a fixture added later")
    for name in ("f0.bin", "f1.bin", "f2.bin"):    # fixtures updated later
        (fixtures / deep / name).write_bytes(b"new " + name.encode())
    (fixtures / "results.db").write_bytes(b"a newer store")
    (root / "mine.txt").write_text("the user's own file")
    workspace.seed_workspace(root)
    assert (root / "comparisons" / "new" / "seeds.csv").read_text() == "a fixture added later"
    assert (root / deep / "f0.bin").read_bytes() == b"new f0.bin"  # untouched: updated
    assert (root / deep / "f1.bin").read_bytes() == b"mine"        # edited: kept
    assert not (root / deep / "f2.bin").exists()                   # deleted: stays deleted
    assert (root / deep / "f3.bin").read_bytes() == bytes([3]) * 20_000
    assert (root / "results.db").read_bytes() == b"db" * 50_000    # a store is never replaced
    assert (root / "mine.txt").read_text() == "the user's own file"
    (root / deep / "f1.bin").unlink()  # a file the manifest lacks is copied only where none is
    (root / workspace.MARKER).write_text("seeded from fixtures/\n")  # an older version's marker
    (root / deep / "f4.bin").write_bytes(b"mine too")
    workspace.seed_workspace(root)
    assert (root / deep / "f1.bin").read_bytes() == b"new f1.bin"
    assert (root / deep / "f4.bin").read_bytes() == b"mine too"
    (fixtures / deep / "f4.bin").write_bytes(b"newer")  # still the user's: never recorded
    (fixtures / deep / "f0.bin").write_bytes(b"newer f0")  # equal to it before: recorded
    os.utime(fixtures / deep / "f0.bin", ns=(1, 1))
    workspace.seed_workspace(root)
    assert (root / deep / "f4.bin").read_bytes() == b"mine too"
    assert (root / deep / "f0.bin").read_bytes() == b"newer f0"
    assert not [p for p in root.rglob(".seeding-*")]


def test_a_workspace_marked_seeded_by_hand_gets_no_fixture_copied(fixtures, tmp_path):
    root = tmp_path / "ws"
    workspace.mark_seeded(root)
    (root / "results.db").write_bytes(b"a test's own store")
    workspace.seed_workspace(root)
    assert listing(root) == {"results.db": b"a test's own store"}


def test_callers_seeding_the_same_new_workspace_at_once_all_succeed(fixtures, tmp_path,
                                                                     monkeypatch):
    monkeypatch.setenv("TAP_WORKSPACE", str(tmp_path / "ws"))
    errors, start = [], threading.Barrier(6)

    def seed():
        start.wait()
        try:
            workspace.workspace_dir()
        except Exception as err:  # noqa: BLE001 - any error fails the test below
            errors.append(err)

    threads = [threading.Thread(target=seed) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    root = tmp_path / "ws"
    assert listing(root) == listing(fixtures)
    assert not [p for p in root.iterdir() if p.name.startswith(".seeding-")]


def test_paths_outside_the_workspace_are_refused(fixtures, tmp_path, monkeypatch):
    monkeypatch.setenv("TAP_WORKSPACE", str(tmp_path / "ws"))
    root = workspace.workspace_dir()
    assert workspace.resolve_in_workspace("eval/x.json") == root / "eval" / "x.json"
    for bad in ("../x", "/etc/passwd", "eval/../../x"):
        with pytest.raises(TapError, match="outside the workspace"):
            workspace.resolve_in_workspace(bad)
    for bad, why in (("eval/a\x00b", "holds a NUL"), ("eval/" + "x" * 300, "longer than 255")):
        with pytest.raises(TapError, match=why):
            workspace.resolve_in_workspace(bad)


def test_a_files_digest_is_the_sha256_of_all_its_bytes(tmp_path):
    """Across the 1 MiB reads, and for an empty file: checkpoints and imported videos are
    named by this digest."""
    big = tmp_path / "big.bin"
    data = bytes(range(256)) * (5 * 4096 + 3)  # 5 MiB and a little: several reads
    big.write_bytes(data)
    assert workspace.file_sha256(big) == hashlib.sha256(data).hexdigest()
    (tmp_path / "empty").write_bytes(b"")
    assert workspace.file_sha256(tmp_path / "empty") == hashlib.sha256(b"").hexdigest()
