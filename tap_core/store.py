"""The results and label store: one row per evaluated (or imported) episode, and failure labels
that are append-only (relabelling adds a row, undo adds an undo row, nothing is overwritten).

SQLite by default (WAL journal, busy timeout, write transactions taken with BEGIN IMMEDIATE so
concurrent writers queue instead of failing), PostgreSQL by URL. The schema version is recorded
in the `meta` table; a database of a newer schema is refused.

Readers open the store with `read_only=True` (SQLite `mode=ro`, or `immutable=1` for the
committed fixtures, which are never written): the schema code does not run, no journal mode is
changed and nothing is created beside the file. `transaction()` groups writes (a whole import)
so that they all commit or none does."""

from __future__ import annotations

import json
import sqlite3
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import pandas as pd
import sqlalchemy as sa
from sqlalchemy.exc import DatabaseError, IntegrityError, OperationalError, ProgrammingError

from tap_core import taxonomy as failures
from tap_core.errors import LabelStoreError

SCHEMA_VERSION = 3  # 2: episodes.split (the evaluation's seed split; NULL = unsplit)
# 3: labels.suggestion_shown (whether the annotator saw the automatic suggestion; NULL = unknown)
SPLIT_NAMES = ("val", "test")  # tap_core.evaluation.protocol.SPLITS holds their seed ranges
SOURCES = ("sim", "import")
MERGE_LOCK = 0x7461705F6C61  # advisory-lock key of label merges (PostgreSQL)
NOTE_MAX = 10_000  # characters in a label's note (the CSV reader's limit covers it)
ROLES = ("annotator", "adjudicator")
RESERVED_NAMES = ("adjudicated", "suggestion")

_md = sa.MetaData()
meta_table = sa.Table(
    "tap_meta",
    _md,
    sa.Column("key", sa.String(64), primary_key=True),
    sa.Column("value", sa.Text, nullable=False),
)
episodes_table = sa.Table(
    "episodes",
    _md,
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
    _md,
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


@dataclass(frozen=True)
class Label:
    """One row of the label history (kind "label"), or an undo marker (kind "undo")."""

    id: int
    uid: str
    episode_id: int
    annotator: str
    role: str
    kind: str
    category: str | None
    subtype: str | None
    onset_frame: int | None
    confidence: float | None
    note: str
    created_at: str
    suggestion_shown: bool | None = None  # whether the suggestion was on screen (None: unknown)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (for export and DataFrames)."""
        return asdict(self)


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


def now_iso() -> str:
    """UTC timestamp with microseconds, sortable as text."""
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _sqlite_file(url: sa.URL) -> Path | None:
    """The database file of an SQLite URL (None for in-memory databases)."""
    if url.database and url.database != ":memory:" and not url.database.startswith("file:"):
        return Path(url.database)
    return None


def _is_fixture(path: Path) -> bool:
    """Whether `path` lies in the repository's committed fixtures/ folder (never written)."""
    fixtures = (Path(__file__).resolve().parents[1] / "fixtures").resolve()
    return fixtures in path.resolve().parents


def _make_read_only_engine(cfg: StoreConfig) -> sa.Engine:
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


def _make_engine(cfg: StoreConfig) -> sa.Engine:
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


class LabelStore:
    """Episodes, evaluation results and failure labels in one SQL database."""

    def __init__(
        self, url: str | None = None, config: StoreConfig | None = None, *, read_only: bool = False
    ) -> None:
        if config is None:
            if url is None:
                from tap_core.workspace import default_db_url

                url = default_db_url()
            config = StoreConfig(url=url)
        self.config = config
        self.url = config.url
        self.read_only = read_only or self._in_fixtures()
        self._tx = threading.local()  # the connection of an open transaction(), per thread
        try:
            if self.read_only:
                self.engine = _make_read_only_engine(config)
                self._check_schema()
            else:
                self.engine = _make_engine(config)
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
        version = self.schema_version()
        if version > SCHEMA_VERSION:
            raise LabelStoreError(
                f"the label store {self._safe_url()} has schema version {version}, newer than "
                f"{SCHEMA_VERSION} which this workbench reads; upgrade tap-workbench to open it"
            )

    def _init_schema(self) -> None:
        for attempt in range(3):
            try:
                with self._write() as conn:
                    _md.create_all(conn, checkfirst=True)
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
                        version = _migrate(conn, version)
                break
            except (IntegrityError, ProgrammingError):  # a concurrent opener created it first
                if attempt == 2:
                    raise
        if version > SCHEMA_VERSION:
            raise LabelStoreError(
                f"the label store {self._safe_url()} has schema version {version}, newer than "
                f"{SCHEMA_VERSION} which this workbench reads; upgrade tap-workbench to open it"
            )

    def _stored_columns(self, table: sa.Table) -> list[sa.Column]:
        """The table's columns the database has: a read-only store of an older schema lacks
        the newer ones (read as None: _decode_episode, Label's defaults)."""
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

    # ---- episodes -------------------------------------------------------------------------

    def add_episode(self, *, if_new: bool = False, **metadata: Any) -> int:
        """Store one evaluated (source "sim") or imported (source "import") episode; returns
        its id. Fields: see EPISODE_FIELDS; `suggestion` and `extras` are JSON-able dicts.
        A uid already stored (by another writer, say) is a LabelStoreError, or with `if_new`
        the stored episode's id: two evaluations writing one store skip what the other stored."""
        row = _episode_row(metadata)
        try:
            with self._write() as conn:
                return int(conn.execute(episodes_table.insert().values(**row))
                           .inserted_primary_key[0])
        except IntegrityError as err:
            stored = self.episode_by_uid(row["uid"]) if row.get("uid") else None
            if stored is None:
                raise LabelStoreError(f"the store refused the episode: "
                                      f"{str(err.orig or err).splitlines()[0]}") from err
            if if_new:
                return stored
            raise LabelStoreError(f"an episode with uid {row['uid']!r} is already stored (id "
                                  f"{stored}); nothing was added") from err

    def episode(self, episode_id: int) -> dict[str, Any]:
        """One episode as a dict (suggestion and extras decoded)."""
        with self._read() as conn:
            row = conn.execute(
                sa.select(*self._episode_cols).where(episodes_table.c.id == int(episode_id))
            ).first()
        if row is None:
            raise LabelStoreError(f"no episode with id {episode_id} in {self._safe_url()}")
        return _decode_episode(row._asdict())

    def episodes(self, failures_only: bool = False) -> list[dict[str, Any]]:
        """All episodes in id order (only failed ones if failures_only)."""
        query = sa.select(*self._episode_cols).order_by(episodes_table.c.id)
        if failures_only:
            query = query.where(
                sa.or_(episodes_table.c.success.is_(None), episodes_table.c.success == sa.false())
            )
        with self._read() as conn:
            return [_decode_episode(r._asdict()) for r in conn.execute(query)]

    def results(self) -> pd.DataFrame:
        """Evaluation results: one row per episode, the suggestion's category and subtype as
        columns and each extras key as an `extras.<key>` column."""
        eps = self.episodes()
        rows = []
        for ep in eps:
            row = {k: v for k, v in ep.items() if k not in ("suggestion", "extras")}
            sugg = ep["suggestion"] or {}
            row["suggestion_category"] = sugg.get("category")
            row["suggestion_subtype"] = sugg.get("subtype")
            row.update({f"extras.{k}": v for k, v in ep["extras"].items()})
            rows.append(row)
        return pd.DataFrame(rows, columns=None if rows else [c.name for c in episodes_table.c])

    def episode_by_uid(self, uid: str) -> int | None:
        """The id of the episode with this uid, if stored."""
        with self._read() as conn:
            return conn.execute(
                sa.select(episodes_table.c.id).where(episodes_table.c.uid == uid)
            ).scalar()

    def update_extras(self, episode_id: int, **fields: Any) -> None:
        """Merge `fields` into an episode's extras (e.g. the final poses of a trace recorded
        again by `tap traces`); the rest of the episode is unchanged."""
        extras = {**self.episode(episode_id)["extras"], **fields}
        try:
            text = json.dumps(_plain(extras))
        except (TypeError, ValueError) as err:
            raise LabelStoreError(f"extras must be JSON-able: {err}") from err
        with self._write() as conn:
            conn.execute(episodes_table.update().where(episodes_table.c.id == int(episode_id))
                         .values(extras=text))

    def rerecord(self, episode_id: int, **row: Any) -> None:
        """Replace an episode's recording (outcome, steps, video, trace, suggestion, extras)
        with a new run of the same job; its id, uid, model, checkpoint, seed and split stay.
        `tap traces --reevaluate` uses it for an episode today's physics ends otherwise.
        Refused once the episode has a label (or had one): a person labelled what is stored."""
        old = self.episode(episode_id)
        if self.history(episode_id):
            raise LabelStoreError(f"episode {episode_id} has labels: a person labelled its "
                                  "stored recording, which is kept")
        new = _episode_row({**{k: old[k] for k in _JOB_FIELDS}, **row})
        changed = {k: v for k, v in new.items() if k not in (*_JOB_FIELDS, "id", "created_at")}
        with self._write() as conn:
            conn.execute(episodes_table.update().where(episodes_table.c.id == int(episode_id))
                         .values(**changed))

    # ---- labels ---------------------------------------------------------------------------

    def add_label(
        self,
        episode_id: int,
        annotator: str,
        category: str,
        subtype: str | None = None,
        onset_frame: int | None = None,
        note: str = "",
        confidence: float | None = None,
        role: str = "annotator",
        uid: str | None = None,
        created_at: str | None = None,
        suggestion_shown: bool | None = None,
    ) -> int:
        """Append a label (the annotator's current label becomes this one); returns its id.
        `suggestion_shown` records whether the automatic suggestion was on screen (agreement
        with the suggestion is measured on the labels made without it)."""
        failures.validate(category, subtype)
        annotator = check_annotator(annotator)
        if role not in ROLES:
            raise LabelStoreError(f"role {role!r} is not one of {', '.join(ROLES)}")
        if confidence is not None and not 0.0 <= float(confidence) <= 1.0:
            raise LabelStoreError(f"confidence {confidence} must lie in [0, 1]")
        if onset_frame is not None and int(onset_frame) < 0:
            raise LabelStoreError(f"onset_frame {onset_frame} must be >= 0")
        if len(note or "") > NOTE_MAX:
            raise LabelStoreError(f"the note has {len(note)} characters; a note holds at most "
                                  f"{NOTE_MAX}")
        row = dict(
            uid=uid or str(uuid.uuid4()),
            episode_id=int(episode_id),
            annotator=annotator,
            role=role,
            kind="label",
            category=category,
            subtype=subtype,
            onset_frame=None if onset_frame is None else int(onset_frame),
            confidence=None if confidence is None else float(confidence),
            note=note or "",
            created_at=created_at or now_iso(),
            suggestion_shown=None if suggestion_shown is None else bool(suggestion_shown),
        )
        with self._write() as conn:
            self._require_episode(conn, episode_id)
            return int(conn.execute(labels_table.insert().values(**row)).inserted_primary_key[0])

    def undo(self, episode_id: int, annotator: str, role: str = "annotator") -> Label | None:
        """Revert the annotator's latest label on the episode to the one before it (appends an
        undo row). Returns the label now current (None if none is left)."""
        annotator = check_annotator(annotator)
        with self._write() as conn:
            self._require_episode(conn, episode_id)
            rows = self._history(conn, episode_id)
            stack = _current_stack(rows, annotator, role)
            if not stack:
                raise LabelStoreError(
                    f"nothing to undo: {annotator!r} has no label on episode {episode_id}"
                )
            conn.execute(
                labels_table.insert().values(
                    uid=str(uuid.uuid4()),
                    episode_id=int(episode_id),
                    annotator=annotator,
                    role=role,
                    kind="undo",
                    note=f"undo of label {stack[-1].uid}",
                    created_at=now_iso(),
                )
            )
        return stack[-2] if len(stack) > 1 else None

    def history(self, episode_id: int) -> list[Label]:
        """Every label and undo ever saved on the episode, oldest first."""
        with self._read() as conn:
            return self._history(conn, episode_id)

    def all_history(self) -> list[Label]:
        """Every label and undo row in the store, oldest first."""
        with self._read() as conn:
            rows = conn.execute(
                sa.select(*self._label_cols)
                .order_by(labels_table.c.created_at, labels_table.c.id)
            )
            return [Label(**r._asdict()) for r in rows]

    def labels(self, episode_id: int | None = None) -> list[Label]:
        """Current labels: for each episode, annotator and role, the latest label not undone."""
        rows = self.history(episode_id) if episode_id is not None else self.all_history()
        stacks: dict[tuple[int, str, str], list[Label]] = {}
        for r in rows:  # replay: a label pushes, an undo pops
            stack = stacks.setdefault((r.episode_id, r.annotator, r.role), [])
            if r.kind == "label":
                stack.append(r)
            elif stack:
                stack.pop()
        return sorted((s[-1] for s in stacks.values() if s), key=lambda lab: lab.id)

    def label_uids(self) -> set[str]:
        """The uids of every stored label and undo row (to merge imports without duplicates)."""
        with self._read() as conn:
            return set(conn.execute(sa.select(labels_table.c.uid)).scalars())

    def insert_history(self, episode_id: int, label: dict[str, Any]) -> bool:
        """Insert a label or undo row exported from another store, keeping its uid and time;
        False (and nothing written) when that uid is already stored."""
        if label.get("kind", "label") == "label":
            failures.validate(label["category"], label.get("subtype"))
        row = {k: label.get(k) for k in LABEL_FIELDS}
        row["note"] = row["note"] or ""
        row["role"] = row["role"] or "annotator"
        row["kind"] = row["kind"] or "label"
        row["annotator"] = check_annotator(row["annotator"])
        with self._write() as conn:
            exists = conn.execute(
                sa.select(labels_table.c.id).where(labels_table.c.uid == row["uid"])
            ).first()
            if exists:
                return False
            self._require_episode(conn, episode_id)
            conn.execute(labels_table.insert().values(episode_id=int(episode_id), **row))
        return True

    def counts(self) -> dict[str, int]:
        """Number of episodes, failed episodes, label rows and labelled episodes."""
        with self._read() as conn:
            n_ep = conn.execute(sa.select(sa.func.count()).select_from(episodes_table)).scalar()
            n_fail = conn.execute(
                sa.select(sa.func.count())
                .select_from(episodes_table)
                .where(
                    sa.or_(
                        episodes_table.c.success.is_(None), episodes_table.c.success == sa.false()
                    )
                )
            ).scalar()
            n_lab = conn.execute(
                sa.select(sa.func.count())
                .select_from(labels_table)
                .where(labels_table.c.kind == "label")
            ).scalar()
        labelled = len({lab.episode_id for lab in self.labels()})
        return {
            "episodes": int(n_ep),
            "failures": int(n_fail),
            "label_rows": int(n_lab),
            "labelled_episodes": labelled,
        }

    def _history(self, conn: sa.Connection, episode_id: int) -> list[Label]:
        rows = conn.execute(
            sa.select(*self._label_cols)
            .where(labels_table.c.episode_id == int(episode_id))
            .order_by(labels_table.c.created_at, labels_table.c.id)
        )
        return [Label(**r._asdict()) for r in rows]

    def _require_episode(self, conn: sa.Connection, episode_id: int) -> None:
        found = conn.execute(
            sa.select(episodes_table.c.id).where(episodes_table.c.id == int(episode_id))
        ).first()
        if found is None:
            raise LabelStoreError(f"no episode with id {episode_id} in {self._safe_url()}")


def _migrate(conn: sa.Connection, version: int) -> int:
    """Bring a store of an older schema up to SCHEMA_VERSION in the open write transaction:
    nothing stored is changed, new columns start as NULL. Returns the new version."""
    if version < 2:  # 1 -> 2: episodes.split; rows stored before it read as unsplit
        have = {c["name"] for c in sa.inspect(conn).get_columns(episodes_table.name)}
        if "split" not in have:
            conn.execute(sa.text("ALTER TABLE episodes ADD COLUMN split VARCHAR(8)"))
    if version < 3:  # 2 -> 3: labels.suggestion_shown; labels saved before it read as unknown
        have = {c["name"] for c in sa.inspect(conn).get_columns(labels_table.name)}
        if "suggestion_shown" not in have:
            conn.execute(sa.text("ALTER TABLE labels ADD COLUMN suggestion_shown BOOLEAN"))
    conn.execute(meta_table.update().where(meta_table.c.key == "schema_version")
                 .values(value=str(SCHEMA_VERSION)))
    return SCHEMA_VERSION


def _current_stack(rows: list[Label], annotator: str, role: str) -> list[Label]:
    """Replay one annotator's history: a label pushes, an undo pops."""
    stack: list[Label] = []
    for r in rows:
        if r.annotator != annotator or r.role != role:
            continue
        if r.kind == "label":
            stack.append(r)
        elif stack:
            stack.pop()
    return stack


def check_annotator(name: str) -> str:
    """The trimmed annotator name; LabelStoreError when empty, too long or reserved."""
    name = (name or "").strip()
    if not name or len(name) > 64:
        raise LabelStoreError(f"annotator name {name!r} must be 1 to 64 characters")
    if name in RESERVED_NAMES:  # would collide with the CSV export's column groups
        raise LabelStoreError(f"annotator name {name!r} is reserved; pick another name")
    return name


# what names an episode's job: a new recording of it (LabelStore.rerecord) keeps these
_JOB_FIELDS = ("uid", "source", "model", "checkpoint", "task", "scenario", "seed", "split",
               "trial", "instruction")


def _episode_row(metadata: dict[str, Any]) -> dict[str, Any]:
    unknown = set(metadata) - set(EPISODE_FIELDS)
    if unknown:
        raise LabelStoreError(
            f"unknown episode fields {sorted(unknown)}; allowed: {', '.join(EPISODE_FIELDS)}"
        )
    row = dict(metadata)
    row.setdefault("source", "sim")
    if row["source"] not in SOURCES:
        raise LabelStoreError(f"source {row['source']!r} is not one of {', '.join(SOURCES)}")
    for key in ("model", "checkpoint", "task", "scenario", "instruction"):
        row[key] = "" if row.get(key) is None else str(row[key])
    for key in ("seed", "trial", "steps"):
        if row.get(key) is not None:
            row[key] = int(row[key])
    if row.get("split") is not None and row["split"] not in SPLIT_NAMES:
        raise LabelStoreError(f"episode field 'split': {row['split']!r} is not one of "
                              f"{', '.join(SPLIT_NAMES)} (or None for an unsplit evaluation)")
    for key in ("success", "partial"):
        if row.get(key) is not None:
            row[key] = bool(row[key])
    for key in ("video", "trace"):
        if row.get(key) is not None:
            row[key] = str(row[key])
    try:
        sugg = row.get("suggestion")
        row["suggestion"] = None if sugg is None else json.dumps(_plain(sugg))
        row["extras"] = json.dumps(_plain(row.get("extras") or {}))
    except (TypeError, ValueError) as err:
        raise LabelStoreError(f"suggestion/extras must be JSON-able: {err}") from err
    row["uid"] = row.get("uid") or str(uuid.uuid4())
    row["created_at"] = row.get("created_at") or now_iso()
    return row


def _plain(value: Any) -> Any:
    """JSON-able copy of dicts/lists holding numpy scalars or arrays."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "to_dict"):
        return _plain(value.to_dict())
    return value


def _decode_episode(row: dict[str, Any]) -> dict[str, Any]:
    for column in episodes_table.c:  # columns newer than a read-only store's schema
        row.setdefault(column.name, None)
    row["suggestion"] = json.loads(row["suggestion"]) if row.get("suggestion") else None
    row["extras"] = json.loads(row["extras"]) if row.get("extras") else {}
    return row


def read_results(url: str) -> pd.DataFrame:
    """The evaluation results of a store, opened read-only (what `tap report` and the pages
    that only read use): nothing is created or changed beside the database file."""
    store = LabelStore(url, read_only=True)
    try:
        return store.results()
    finally:
        store.close()
