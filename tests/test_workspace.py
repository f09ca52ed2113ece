"""The workspace: seeded from fixtures/ once, also when two callers seed it at once, and
user paths confined to it."""

from __future__ import annotations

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
            if p.is_file() and p.name != ".seeded"}


def test_seeding_copies_fixtures_once_and_keeps_what_the_user_wrote(fixtures, tmp_path,
                                                                    monkeypatch):
    monkeypatch.setenv("TAP_WORKSPACE", str(tmp_path / "ws"))
    root = workspace.workspace_dir()
    assert listing(root) == listing(fixtures)
    (root / "results.db").write_bytes(b"labels")
    (root / ".seeded").unlink()  # even a re-seed copies only what is missing
    workspace.workspace_dir()
    assert (root / "results.db").read_bytes() == b"labels"
    assert not [p for p in root.iterdir() if p.name.startswith(".seeding-")]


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
