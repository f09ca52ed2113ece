"""Schema 2 of the results store: episodes.split, and the migration of a schema-1 store (a copy
of the committed fixtures/results.db taken back to schema 1: the split column dropped; the
fixtures are never opened for writing here)."""

from __future__ import annotations

import shutil
import sqlite3

import pytest

from tap_core.errors import LabelStoreError
from tap_core.store import SCHEMA_VERSION, LabelStore, read_results
from tap_core.workspace import FIXTURES

FIXTURE_ROWS = read_results(f"sqlite:///{FIXTURES / 'results.db'}")


@pytest.fixture
def old_store(tmp_path) -> str:
    """A copy of the fixtures' store as schema 1 wrote it (no split column)."""
    db = tmp_path / "results.db"
    shutil.copy(FIXTURES / "results.db", db)
    with sqlite3.connect(db) as conn:
        conn.execute("ALTER TABLE episodes DROP COLUMN split")
        conn.execute("UPDATE tap_meta SET value='1' WHERE key='schema_version'")
        columns = {row[1] for row in conn.execute("PRAGMA table_info(episodes)")}
    assert "split" not in columns
    return f"sqlite:///{db}"


def test_old_store_reads_read_only_as_unsplit(old_store) -> None:
    store = LabelStore(old_store, read_only=True)
    assert store.schema_version() == 1
    df = store.results()
    assert len(df) == len(FIXTURE_ROWS) and df["split"].isna().all()
    assert df["seed"].tolist() == FIXTURE_ROWS["seed"].tolist()
    assert store.episode(int(df["id"].iloc[0]))["split"] is None
    store.close()


def test_old_store_migrates_on_open_and_keeps_every_row(old_store) -> None:
    reader = LabelStore(old_store, read_only=True)
    before = reader.episodes()
    reader.close()
    store = LabelStore(old_store)
    assert store.schema_version() == SCHEMA_VERSION == 4
    new = store.add_episode(model="m", task="push_pumpkin_left", seed=30007, split="test",
                            success=True)
    after = {ep["id"]: ep for ep in store.episodes()}
    store.close()
    assert [after[ep["id"]] for ep in before] == before  # nothing stored was changed
    assert all(ep["split"] is None for ep in before)
    assert (after[new]["split"], after[new]["seed"]) == ("test", 30007)
    store = LabelStore(old_store)  # opening again: already migrated, nothing to do
    assert store.schema_version() == 4 and len(store.episodes()) == len(FIXTURE_ROWS) + 1
    store.close()
    reread = read_results(old_store)
    assert reread["split"].isna().sum() == len(FIXTURE_ROWS) and (reread["split"] == "test").sum() == 1


def test_split_values_are_checked(tmp_path) -> None:
    store = LabelStore(f"sqlite:///{tmp_path}/r.db")
    with pytest.raises(LabelStoreError, match=r"episode field 'split': 'train' is not one of "
                                              r"val, test \(or None"):
        store.add_episode(model="m", seed=1, split="train")
    assert store.episode(store.add_episode(model="m", seed=1))["split"] is None
    store.close()


def test_a_schema_2_store_reads_its_labels_and_migrates_to_record_the_suggestion_shown(
        tmp_path) -> None:
    """Schema 3 adds labels.suggestion_shown: a label saved before it reads as unknown (None),
    read-only or after the migration, and a new label records it."""
    db = tmp_path / "results.db"
    shutil.copy(FIXTURES / "results.db", db)
    with sqlite3.connect(db) as conn:  # the fixtures' store as schema 2 wrote it
        for column in ("suggestion_shown", "person_role", "imported_by", "prev_hash",
                       "row_hash"):
            if column in {r[1] for r in conn.execute("PRAGMA table_info(labels)")}:
                conn.execute(f"ALTER TABLE labels DROP COLUMN {column}")
        conn.execute("DELETE FROM tap_meta WHERE key = 'label_chain_head'")
        conn.execute("UPDATE tap_meta SET value = '2' WHERE key = 'schema_version'")
        conn.execute("INSERT INTO labels (uid, episode_id, annotator, role, kind, category, note,"
                     " created_at) VALUES ('u1', 1, 'ann', 'annotator', 'label', 'semantic', '',"
                     " '2026-01-01T00:00:00')")
    url = f"sqlite:///{db}"
    reader = LabelStore(url, read_only=True)
    assert [(lab.uid, lab.suggestion_shown) for lab in reader.labels(1)] == [("u1", None)]
    reader.close()
    store = LabelStore(url)
    assert store.schema_version() == 4
    store.add_label(1, "bob", "execution", "slip", suggestion_shown=False)
    got = {lab.annotator: lab.suggestion_shown for lab in store.labels(1)}
    assert store.verify().holds  # the label it held is chained by the migration
    store.close()
    assert got == {"ann": None, "bob": False}
