"""The store's SQL schema: its tables, the version recorded in `tap_meta`, the fields callers
pass for an episode or a label, and the migration of an older store to this schema."""

from __future__ import annotations

from datetime import datetime, timezone

import sqlalchemy as sa

from tap_core.errors import LabelStoreError

# what each version added (migrate() brings an older store up to it):
# 2: episodes.split (the evaluation's seed split; NULL = unsplit)
# 3: labels.suggestion_shown (whether the annotator saw the automatic suggestion; NULL = unknown)
# 4: labels.person_role (the labeller's role: annotator, reviewer, admin; NULL = unknown),
#    labels.imported_by (who imported the row; NULL = saved here), labels.prev_hash and
#    labels.row_hash (the tamper-evident chain, tap_core.store.chain) and tap_meta's chain head
SCHEMA_VERSION = 4
SPLIT_NAMES = ("val", "test")  # tap_core.evaluation.protocol.SPLITS holds their seed ranges
SOURCES = ("sim", "import")
ANNOTATOR_MAX = 64  # characters in an annotator's name
TEXT_MAX = 1_000  # characters in an episode's model, checkpoint, task, scenario or instruction
FUTURE_SKEW_S = 300  # a stored time may lie this far ahead of the clock (another host's skew)
NOTE_MAX = 10_000  # characters in a label's note (the CSV reader's limit covers it)
# what a label is: an annotator's, the adjudicated one, or a gold answer an admin fixed (checks
# annotators: tap_core.failures.agreement.gold_accuracy)
ROLES = ("annotator", "adjudicator", "gold")
PERSON_ROLES = ("annotator", "reviewer", "admin")  # who labelled (tap_core.identity)
RESERVED_NAMES = ("adjudicated", "gold", "suggestion")

metadata = sa.MetaData()
meta_table = sa.Table(
    "tap_meta",
    metadata,
    sa.Column("key", sa.String(64), primary_key=True),
    sa.Column("value", sa.Text, nullable=False),
)
episodes_table = sa.Table(
    "episodes",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("uid", sa.String(36), nullable=False, unique=True),
    sa.Column("source", sa.String(16), nullable=False),
    sa.Column("model", sa.Text, nullable=False, server_default=""),
    sa.Column("checkpoint", sa.Text, nullable=False, server_default=""),
    sa.Column("task", sa.Text, nullable=False, server_default=""),
    sa.Column("scenario", sa.Text, nullable=False, server_default=""),
    sa.Column("seed", sa.Integer),
    sa.Column("split", sa.String(8)),  # "val" | "test" | NULL (unsplit: seeds outside both)
    sa.Column("trial", sa.Integer),
    sa.Column("success", sa.Boolean),
    sa.Column("partial", sa.Boolean),
    sa.Column("steps", sa.Integer),
    sa.Column("video", sa.Text),
    sa.Column("trace", sa.Text),
    sa.Column("instruction", sa.Text, nullable=False, server_default=""),
    sa.Column("suggestion", sa.Text),  # JSON {category, subtype, evidence, onset_frame}
    sa.Column("extras", sa.Text, nullable=False, server_default="{}"),  # JSON
    sa.Column("created_at", sa.String(32), nullable=False),
)
labels_table = sa.Table(
    "labels",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("uid", sa.String(36), nullable=False, unique=True),
    sa.Column("episode_id", sa.Integer, sa.ForeignKey("episodes.id"), nullable=False, index=True),
    sa.Column("annotator", sa.String(64), nullable=False),
    sa.Column("role", sa.String(16), nullable=False, server_default="annotator"),
    sa.Column("kind", sa.String(8), nullable=False, server_default="label"),  # label | undo
    sa.Column("category", sa.String(16)),
    sa.Column("subtype", sa.String(32)),
    sa.Column("onset_frame", sa.Integer),
    sa.Column("confidence", sa.Float),
    sa.Column("note", sa.Text, nullable=False, server_default=""),
    sa.Column("created_at", sa.String(32), nullable=False),
    sa.Column("suggestion_shown", sa.Boolean),  # NULL: unknown (labels saved before schema 3)
    sa.Column("person_role", sa.String(16)),  # NULL: unknown (labels saved before schema 4)
    sa.Column("imported_by", sa.String(64)),  # NULL: saved in this store
    sa.Column("prev_hash", sa.String(64)),
    sa.Column("row_hash", sa.String(64)),
)

# a label row as stores exchange it (export, import, merge)
LABEL_FIELDS = ("uid", "annotator", "role", "kind", "category", "subtype", "onset_frame",
                "confidence", "note", "created_at", "suggestion_shown")
EPISODE_FIELDS = (
    "model",
    "checkpoint",
    "task",
    "scenario",
    "seed",
    "split",
    "trial",
    "success",
    "partial",
    "steps",
    "video",
    "trace",
    "instruction",
    "suggestion",
    "extras",
    "source",
    "uid",
    "created_at",
)


def now_iso() -> str:
    """UTC timestamp with microseconds, sortable as text."""
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def check_time(text: str) -> str:
    """An imported time as the store writes it (UTC, microseconds, Z). LabelStoreError when
    it is not an ISO 8601 time or lies in the future: it is shown, never used for order."""
    try:
        when = datetime.fromisoformat(str(text).strip().replace("Z", "+00:00"))
    except ValueError:
        raise LabelStoreError(f"{text!r} is not an ISO 8601 time such as "
                              f"{now_iso()!r}") from None
    when = when if when.tzinfo else when.replace(tzinfo=timezone.utc)
    when = when.astimezone(timezone.utc)
    if (when - datetime.now(timezone.utc)).total_seconds() > FUTURE_SKEW_S:
        raise LabelStoreError(f"the time {text!r} lies in the future")
    return when.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def migrate(conn: sa.Connection, version: int) -> int:
    """Bring a store of an older schema up to SCHEMA_VERSION in the open write transaction:
    nothing stored is changed, new columns start as NULL (the caller then chains the labels a
    store of schema < 4 held, `chain.start`). Returns the new version."""
    if version < 2:  # 1 -> 2: episodes.split; rows stored before it read as unsplit
        have = {c["name"] for c in sa.inspect(conn).get_columns(episodes_table.name)}
        if "split" not in have:
            conn.execute(sa.text("ALTER TABLE episodes ADD COLUMN split VARCHAR(8)"))
    if version < 3:  # 2 -> 3: labels.suggestion_shown; labels saved before it read as unknown
        have = {c["name"] for c in sa.inspect(conn).get_columns(labels_table.name)}
        if "suggestion_shown" not in have:
            conn.execute(sa.text("ALTER TABLE labels ADD COLUMN suggestion_shown BOOLEAN"))
    if version < 4:  # 3 -> 4: who labelled in which role, imports, the chain (chained by caller)
        have = {c["name"] for c in sa.inspect(conn).get_columns(labels_table.name)}
        for name, kind in (("person_role", "VARCHAR(16)"), ("imported_by", "VARCHAR(64)"),
                           ("prev_hash", "VARCHAR(64)"), ("row_hash", "VARCHAR(64)")):
            if name not in have:
                conn.execute(sa.text(f"ALTER TABLE labels ADD COLUMN {name} {kind}"))
    conn.execute(meta_table.update().where(meta_table.c.key == "schema_version")
                 .values(value=str(SCHEMA_VERSION)))
    return SCHEMA_VERSION
