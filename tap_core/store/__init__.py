"""The results and label store: one row per evaluated (or imported) episode, and failure labels
that are append-only (relabelling adds a row, undo adds an undo row, nothing is overwritten).

SQLite by default, PostgreSQL by URL; the schema version is recorded in the `meta` table and a
database of a newer schema is refused. Readers open the store with `read_only=True`: nothing is
created or changed beside the file. `transaction()` groups writes (a whole import) so that they
all commit or none does.

- `schema`: the tables, the schema version and the migration of an older store;
- `engine`: `StoreConfig`, the SQLite/PostgreSQL engines and `Database` (open, transactions);
- `results`: `ResultsStore`, the evaluated episodes, and `read_results`;
- `labels`: `LabelLog`, the append-only label log, and `Label`;
- `label_store`: `LabelStore`, both of them on one database (what callers open)."""

from tap_core.store.engine import (
    MERGE_LOCK,
    Database,
    StoreConfig,
    make_engine,
    make_read_only_engine,
)
from tap_core.store.label_store import LabelStore
from tap_core.store.labels import Label, LabelLog, check_annotator, check_note
from tap_core.store.results import (
    JOB_FIELDS,
    ResultsStore,
    decode_episode,
    episode_row,
    read_results,
)
from tap_core.store.schema import (
    EPISODE_FIELDS,
    LABEL_FIELDS,
    NOTE_MAX,
    PERSON_ROLES,
    RESERVED_NAMES,
    ROLES,
    SCHEMA_VERSION,
    SOURCES,
    SPLIT_NAMES,
    TEXT_MAX,
    check_time,
    episodes_table,
    labels_table,
    meta_table,
    metadata,
    migrate,
    now_iso,
)

__all__ = [
    "EPISODE_FIELDS",
    "JOB_FIELDS",
    "LABEL_FIELDS",
    "MERGE_LOCK",
    "NOTE_MAX",
    "PERSON_ROLES",
    "RESERVED_NAMES",
    "ROLES",
    "SCHEMA_VERSION",
    "SOURCES",
    "SPLIT_NAMES",
    "TEXT_MAX",
    "Database",
    "Label",
    "LabelLog",
    "LabelStore",
    "ResultsStore",
    "StoreConfig",
    "check_annotator",
    "check_note",
    "check_time",
    "decode_episode",
    "episode_row",
    "episodes_table",
    "labels_table",
    "make_engine",
    "make_read_only_engine",
    "meta_table",
    "metadata",
    "migrate",
    "now_iso",
    "read_results",
]
