"""The label log as a hash chain: every label or undo row carries the hash of the row before it
and its own, and `tap_meta` holds the newest hash, so editing, deleting, reordering or
truncating rows is found by `verify` (`tap labels verify`), naming the first broken record.

A row's hash covers every field a person's word rests on (CHAIN_FIELDS) and the previous hash;
rows are chained in the store's own order (ids), one store-wide chain, appended under the write
transaction (SQLite's BEGIN IMMEDIATE, PostgreSQL's advisory lock)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

import sqlalchemy as sa

from tap_core.store.schema import labels_table, meta_table

CHAIN_FIELDS = ("uid", "episode_id", "annotator", "role", "kind", "category", "subtype",
                "onset_frame", "confidence", "note", "created_at", "suggestion_shown",
                "person_role", "imported_by")
HEAD_KEY = "label_chain_head"  # tap_meta: the newest row's hash
CHAIN_LOCK = 0x7461705F6368  # advisory-lock key of appends (PostgreSQL)


def record_hash(prev: str, row: dict[str, Any]) -> str:
    """sha256 of the previous hash and the row's CHAIN_FIELDS, as canonical JSON."""
    values = [bool(row[k]) if k == "suggestion_shown" and row.get(k) is not None
              else row.get(k) for k in CHAIN_FIELDS]
    body = json.dumps([prev, *values], ensure_ascii=False, separators=(",", ":"))
    return hashlib.sha256(body.encode()).hexdigest()


def append(conn: sa.Connection, row: dict[str, Any]) -> int:
    """Insert a label row chained to the newest one; returns its id (in the caller's write
    transaction)."""
    if conn.dialect.name == "postgresql":
        conn.execute(sa.text("SELECT pg_advisory_xact_lock(:key)"), {"key": CHAIN_LOCK})
    prev = _head(conn)
    row = {**row, "prev_hash": prev}
    row["row_hash"] = record_hash(prev, row)
    new_id = int(conn.execute(labels_table.insert().values(**row)).inserted_primary_key[0])
    _set_head(conn, row["row_hash"])
    return new_id


def start(conn: sa.Connection) -> None:
    """Chain the rows a store held before it had the chain (the migration to schema 4)."""
    prev = ""
    rows = conn.execute(sa.select(labels_table).order_by(labels_table.c.id)).mappings().all()
    for row in rows:
        digest = record_hash(prev, dict(row))
        conn.execute(labels_table.update().where(labels_table.c.id == row["id"])
                     .values(prev_hash=prev, row_hash=digest))
        prev = digest
    _set_head(conn, prev)


@dataclass(frozen=True)
class Verdict:
    """What `verify` found: `records` checked, and the first broken one (None: the chain holds)."""

    records: int
    broken_id: int | None = None
    broken_uid: str | None = None
    why: str = ""
    chained: bool = True  # False: a store of an older schema, with no chain to check

    @property
    def holds(self) -> bool:
        return self.chained and self.broken_id is None and not self.why

    def __str__(self) -> str:
        if not self.chained:
            return f"no label chain to check: {self.why}"
        if self.holds:
            return f"the label chain holds: {self.records} records"
        where = f"record {self.broken_id} (uid {self.broken_uid})" if self.broken_id else "its end"
        return f"the label chain is broken at {where}: {self.why}"


def verify(conn: sa.Connection) -> Verdict:
    """Walk the chain from the first row; the first row whose hash or link does not hold."""
    have = {c["name"] for c in sa.inspect(conn).get_columns(labels_table.name)}
    if "row_hash" not in have:
        return Verdict(0, None, None, "this store predates the chain (schema 3 or older): "
                       "open it once for writing (any tap labels command) to chain its "
                       "records", chained=False)
    prev, n = "", 0
    rows = conn.execute(sa.select(labels_table).order_by(labels_table.c.id)).mappings()
    for row in rows:
        n += 1
        if row["prev_hash"] != prev:
            return Verdict(n, row["id"], row["uid"], "it does not follow the record before it "
                           "(a record was deleted, inserted or moved before it)")
        if row["row_hash"] != record_hash(prev, dict(row)):
            return Verdict(n, row["id"], row["uid"], "its fields do not match its hash (it was "
                           "edited)")
        prev = row["row_hash"]
    if _head(conn) != prev:
        return Verdict(n, None, None, "the newest record the store wrote is missing (records "
                       "were deleted from the end)")
    return Verdict(n)


def _head(conn: sa.Connection) -> str:
    value = conn.execute(sa.select(meta_table.c.value)
                         .where(meta_table.c.key == HEAD_KEY)).scalar()
    return value or ""


def _set_head(conn: sa.Connection, digest: str) -> None:
    done = conn.execute(meta_table.update().where(meta_table.c.key == HEAD_KEY)
                        .values(value=digest)).rowcount
    if not done:
        conn.execute(meta_table.insert().values(key=HEAD_KEY, value=digest))
