"""The store's database connection: SQLite by default (WAL journal, busy timeout, write
transactions taken with BEGIN IMMEDIATE so concurrent writers queue instead of failing),
PostgreSQL by URL. `Database` opens it, creates or migrates the schema (or, read-only, checks
it), and hands out the connections that reads, writes and `transaction()` use.

Readers open the store with `read_only=True` (SQLite `mode=ro`, or `immutable=1` for the
committed fixtures, which are never written): the schema code does not run, no journal mode is
changed and nothing is created beside the file."""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.exc import DatabaseError, IntegrityError, OperationalError, ProgrammingError

from tap_core import workspace
from tap_core.errors import LabelStoreError
from tap_core.store.chain import start as start_chain
from tap_core.store.schema import (
    SCHEMA_VERSION,
    episodes_table,
    labels_table,
    meta_table,
    metadata,
    migrate,
)

MERGE_LOCK = 0x7461705F6C61  # advisory-lock key of label merges (PostgreSQL)


@dataclass
class StoreConfig:
    """How the store talks to its database."""

    url: str  # SQLAlchemy URL; sqlite:///path or postgresql+psycopg://...
    busy_timeout_s: float = 30.0  # SQLite: how long a writer waits for the lock
    synchronous: str = "FULL"  # SQLite PRAGMA synchronous (FULL: a commit survives a crash)

    def __post_init__(self) -> None:
        if not self.url or "://" not in self.url:
            raise LabelStoreError(f"store url {self.url!r} is not an SQLAlchemy URL")
        if self.busy_timeout_s <= 0:
            raise LabelStoreError(f"busy_timeout_s must be > 0, got {self.busy_timeout_s}")
        if self.synchronous not in ("NORMAL", "FULL", "EXTRA"):
            raise LabelStoreError(f"synchronous {self.synchronous!r} not in NORMAL, FULL, EXTRA")


def _sqlite_file(url: sa.URL) -> Path | None:
    """The database file of an SQLite URL (None for in-memory databases)."""
    if url.database and url.database != ":memory:" and not url.database.startswith("file:"):
        return Path(url.database)
    return None


def _is_fixture(path: Path) -> bool:
    """Whether `path` lies in the repository's committed fixtures/ folder (never written)."""
    return workspace.FIXTURES.resolve() in path.resolve().parents


def make_read_only_engine(cfg: StoreConfig) -> sa.Engine:
    """An engine that cannot write: SQLite through a `mode=ro` URI (`immutable=1` in fixtures/),
    PostgreSQL with read-only transactions."""
    url = sa.make_url(cfg.url)
    if url.get_backend_name() != "sqlite":
        return sa.create_engine(url, pool_pre_ping=True, connect_args={
            "options": "-c default_transaction_read_only=on"})
    path = _sqlite_file(url)
    if path is None or not path.is_file():
        raise LabelStoreError(f"cannot open the label store {cfg.url} read-only: no such file")
    flag = "immutable=1" if _is_fixture(path) else "mode=ro"
    uri = f"{path.resolve().as_uri()}?{flag}"

    def connect() -> sqlite3.Connection:
        conn = sqlite3.connect(uri, uri=True, timeout=cfg.busy_timeout_s, check_same_thread=False)
        conn.execute("PRAGMA query_only=ON")
        return conn

    return sa.create_engine("sqlite://", creator=connect)


def make_engine(cfg: StoreConfig) -> sa.Engine:
    """An engine for reading and writing; an SQLite file's folder is created."""
    url = sa.make_url(cfg.url)
    if url.get_backend_name() != "sqlite":
        return sa.create_engine(url, pool_pre_ping=True)
    path = _sqlite_file(url)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
    engine = sa.create_engine(url, connect_args={"timeout": cfg.busy_timeout_s})

    @sa.event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # let SQLAlchemy's BEGIN below take over
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute(f"PRAGMA busy_timeout={int(cfg.busy_timeout_s * 1000)}")
        cur.execute(f"PRAGMA synchronous={cfg.synchronous}")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.close()

    @sa.event.listens_for(engine, "begin")
    def _on_begin(conn: sa.Connection) -> None:
        write = conn.get_execution_options().get("tap_write", False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if write else "BEGIN")

    return engine


class Database:
    """An open store database of this schema: its engine, the columns of each table it holds,
    and the connections for reads, writes and transactions."""

    def __init__(
        self, url: str | None = None, config: StoreConfig | None = None, *, read_only: bool = False
    ) -> None:
        if config is None:
            if url is None:
                url = workspace.default_db_url()
            config = StoreConfig(url=url)
        self.config = config
        self.url = config.url
        self.read_only = read_only or self._in_fixtures()
        self._tx = threading.local()  # the connection of an open transaction(), per thread
        try:
            if self.read_only:
                self.engine = make_read_only_engine(config)
                self._check_schema()
            else:
                self.engine = make_engine(config)
                self._init_schema()
            self._episode_cols = self._stored_columns(episodes_table)
            self._label_cols = self._stored_columns(labels_table)
        except DatabaseError as err:  # not a database, unreachable server, bad credentials
            msg = str(err.orig or err).splitlines()[0]
            raise LabelStoreError(f"cannot open the label store {self._safe_url()}: {msg}") from err

    def _in_fixtures(self) -> bool:
        """A SQLite store inside the committed fixtures/ opens read-only whatever the caller
        asked: writing would change the committed file (and its journal mode)."""
        url = sa.make_url(self.url)
        path = _sqlite_file(url) if url.get_backend_name() == "sqlite" else None
        return path is not None and _is_fixture(path)

    def _safe_url(self) -> str:
        return sa.make_url(self.url).render_as_string(hide_password=True)

    @contextmanager
    def transaction(self) -> Iterator[None]:
        """Run the enclosed writes and reads in one transaction: all commit, or (on any
        exception) none does. Nested calls join the outer transaction."""
        if getattr(self._tx, "conn", None) is not None:
            yield
            return
        with self._write() as conn:
            self._tx.conn = conn
            try:
                yield
            finally:
                self._tx.conn = None

    def serialize_merges(self) -> None:
        """Inside transaction(): wait until no other merge into this store runs, so that N
        concurrent merges store what N sequential ones do. PostgreSQL takes a transaction-level
        advisory lock; SQLite's writers are serialized by the database lock already."""
        conn = getattr(self._tx, "conn", None)
        if conn is None:
            raise LabelStoreError("serialize_merges() must run inside transaction()")
        if conn.dialect.name == "postgresql":
            conn.execute(sa.text("SELECT pg_advisory_xact_lock(:key)"), {"key": MERGE_LOCK})

    @contextmanager
    def _read(self) -> Iterator[sa.Connection]:
        """A connection for reading: the open transaction's, so that it sees its own writes."""
        conn = getattr(self._tx, "conn", None)
        if conn is not None:
            yield conn
            return
        with self.engine.connect() as conn:
            yield conn

    @contextmanager
    def _write(self) -> Iterator[sa.Connection]:
        if self.read_only:
            raise LabelStoreError(
                f"the label store {self._safe_url()} is opened read-only; nothing was saved"
            )
        conn = getattr(self._tx, "conn", None)
        if conn is not None:  # inside transaction(): its commit or rollback decides
            yield conn
            return
        try:
            with self.engine.connect() as conn:
                conn = conn.execution_options(tap_write=True)
                with conn.begin():
                    yield conn
        except OperationalError as err:  # locked past the busy timeout, disk full, server gone
            msg = str(err.orig or err).splitlines()[0]
            raise LabelStoreError(
                f"the label store {self._safe_url()} refused the write ({msg}); nothing was "
                "saved, try again"
            ) from err

    def _check_schema(self) -> None:
        """Read-only open: the file must hold the store's tables, of a schema we read."""
        if not sa.inspect(self.engine).has_table(meta_table.name):
            raise LabelStoreError(
                f"{self._safe_url()} is not a TAP results store (it has no "
                f"{meta_table.name!r} table)"
            )
        self._refuse_newer(self.schema_version())

    def _init_schema(self) -> None:
        for attempt in range(3):
            try:
                with self._write() as conn:
                    metadata.create_all(conn, checkfirst=True)
                    row = conn.execute(
                        sa.select(meta_table.c.value).where(meta_table.c.key == "schema_version")
                    ).first()
                    if row is None:
                        conn.execute(
                            meta_table.insert().values(
                                key="schema_version", value=str(SCHEMA_VERSION)
                            )
                        )
                        version = SCHEMA_VERSION
                    else:
                        version = int(row[0])
                    if version < SCHEMA_VERSION:
                        old, version = version, migrate(conn, version)
                        if old < 4:
                            start_chain(conn)
                break
            except (IntegrityError, ProgrammingError):  # a concurrent opener created it first
                if attempt == 2:
                    raise
        self._refuse_newer(version)

    def _refuse_newer(self, version: int) -> None:
        if version > SCHEMA_VERSION:
            raise LabelStoreError(
                f"the label store {self._safe_url()} has schema version {version}, newer than "
                f"{SCHEMA_VERSION} which this workbench reads; upgrade tap-workbench to open it"
            )

    def _stored_columns(self, table: sa.Table) -> list[sa.Column]:
        """The table's columns the database has: a read-only store of an older schema lacks
        the newer ones (read as None: decode_episode, Label's defaults)."""
        with self._read() as conn:
            have = {c["name"] for c in sa.inspect(conn).get_columns(table.name)}
        return [c for c in table.c if c.name in have]

    def schema_version(self) -> int:
        """The schema version recorded in the database."""
        with self._read() as conn:
            return int(
                conn.execute(
                    sa.select(meta_table.c.value).where(meta_table.c.key == "schema_version")
                ).scalar_one()
            )

    def close(self) -> None:
        """Release the database connections."""
        self.engine.dispose()
