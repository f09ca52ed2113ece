"""Stores open read-only where they are only read: the committed fixtures stay byte-identical
under `tap report` and every page, and a read-only store refuses writes and creates nothing."""

from __future__ import annotations

import hashlib
import sqlite3
from pathlib import Path

import pytest

from tap_core.cli import main
from tap_core.errors import LabelStoreError
from tap_core.store import LabelStore, read_results
from tap_core.workspace import FIXTURES
from tests.conftest import run_app

PAGES = sorted((Path(__file__).resolve().parents[1] / "pages").glob("*.py"))
needs_fixtures = pytest.mark.skipif(not (FIXTURES / "results.db").is_file(),
                                    reason="fixtures/results.db not produced yet")


def tree_hash(root: Path) -> dict[str, str]:
    """Every file under root (names included) -> its sha256."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@needs_fixtures
def test_committed_store_is_in_rollback_journal_mode():
    """A WAL database makes even a read-only reader leave -wal / -shm files beside it."""
    with open(FIXTURES / "results.db", "rb") as fh:
        header = fh.read(20)
    assert header[18:20] == b"\x01\x01"  # file format versions 1/1: legacy (DELETE) journal


@needs_fixtures
def test_tap_report_and_every_page_leave_fixtures_byte_identical(monkeypatch, tmp_path, capsys):
    before = tree_hash(FIXTURES)
    assert main(["report"]) == 0
    assert "Real-world protocol" in capsys.readouterr().out
    for page in PAGES:  # a workspace seeded from fixtures/ on first use
        at = run_app(monkeypatch, str(page), tmp_path / f"ws-{page.stem}")
        assert not at.exception, (page.name, at.exception)
    after = tree_hash(FIXTURES)
    assert after == before, sorted(set(after) ^ set(before)) or "a file changed"


def test_read_only_store_refuses_writes_and_creates_nothing(tmp_path):
    db = tmp_path / "r.db"
    writer = LabelStore(f"sqlite:///{db}")
    writer.add_episode(model="tap", success=False)
    writer.close()
    con = sqlite3.connect(db)
    con.execute("PRAGMA journal_mode=DELETE")
    con.close()
    listing = sorted(p.name for p in tmp_path.iterdir())
    digest = hashlib.sha256(db.read_bytes()).hexdigest()
    reader = LabelStore(f"sqlite:///{db}", read_only=True)
    assert len(reader.results()) == 1 and reader.counts()["failures"] == 1
    with pytest.raises(LabelStoreError, match="read-only; nothing was saved"):
        reader.add_episode(model="bc")
    with pytest.raises(LabelStoreError, match="read-only"):
        reader.add_label(1, "ann", "semantic")
    reader.close()
    assert len(read_results(f"sqlite:///{db}")) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == listing
    assert hashlib.sha256(db.read_bytes()).hexdigest() == digest


def test_read_only_open_of_a_foreign_or_missing_database_is_refused(tmp_path):
    other = tmp_path / "other.db"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE t (x)")
    con.close()
    digest = hashlib.sha256(other.read_bytes()).hexdigest()
    with pytest.raises(LabelStoreError, match="not a TAP results store"):
        LabelStore(f"sqlite:///{other}", read_only=True)
    assert hashlib.sha256(other.read_bytes()).hexdigest() == digest
    with pytest.raises(LabelStoreError, match="no such file"):
        LabelStore(f"sqlite:///{tmp_path / 'missing.db'}", read_only=True)
    assert not (tmp_path / "missing.db").exists()


@needs_fixtures
def test_a_store_inside_fixtures_opens_read_only_whatever_is_asked():
    store = LabelStore(f"sqlite:///{FIXTURES / 'results.db'}")
    assert store.read_only
    with pytest.raises(LabelStoreError, match="read-only"):
        store.add_episode(model="x")
    store.close()
