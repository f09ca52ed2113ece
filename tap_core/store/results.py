"""The evaluated episodes: one row per evaluated (or imported) episode with its outcome,
recording and automatic suggestion, and the results table the reports and pages read."""

from __future__ import annotations

import json
import uuid
from typing import Any

import pandas as pd
import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError

from tap_core.errors import LabelStoreError
from tap_core.store.engine import Database
from tap_core.store.schema import (
    EPISODE_FIELDS,
    SOURCES,
    SPLIT_NAMES,
    episodes_table,
    labels_table,
    now_iso,
)

# what names an episode's job: a new recording of it (ResultsStore.rerecord) keeps these
JOB_FIELDS = ("uid", "source", "model", "checkpoint", "task", "scenario", "seed", "split",
              "trial", "instruction")


class ResultsStore(Database):
    """The episodes of a store: add, read, and record again."""

    def add_episode(self, *, if_new: bool = False, **metadata: Any) -> int:
        """Store one evaluated (source "sim") or imported (source "import") episode; returns
        its id. Fields: see EPISODE_FIELDS; `suggestion` and `extras` are JSON-able dicts.
        A uid already stored (by another writer, say) is a LabelStoreError, or with `if_new`
        the stored episode's id: two evaluations writing one store skip what the other stored."""
        row = episode_row(metadata)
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
        return decode_episode(row._asdict())

    def episodes(self, failures_only: bool = False) -> list[dict[str, Any]]:
        """All episodes in id order (only failed ones if failures_only)."""
        query = sa.select(*self._episode_cols).order_by(episodes_table.c.id)
        if failures_only:
            query = query.where(
                sa.or_(episodes_table.c.success.is_(None), episodes_table.c.success == sa.false())
            )
        with self._read() as conn:
            return [decode_episode(r._asdict()) for r in conn.execute(query)]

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
        self._update_episode(episode_id, extras=text)

    def rerecord(self, episode_id: int, **row: Any) -> None:
        """Replace an episode's recording (outcome, steps, video, trace, suggestion, extras)
        with a new run of the same job; its id, uid, model, checkpoint, seed and split stay.
        `tap traces --reevaluate` uses it for an episode today's physics ends otherwise.
        Refused once the episode has a label (or had one): a person labelled what is stored."""
        old = self.episode(episode_id)
        if self._has_labels(episode_id):
            raise LabelStoreError(f"episode {episode_id} has labels: a person labelled its "
                                  "stored recording, which is kept")
        new = episode_row({**{k: old[k] for k in JOB_FIELDS}, **row})
        changed = {k: v for k, v in new.items() if k not in (*JOB_FIELDS, "id", "created_at")}
        self._update_episode(episode_id, **changed)

    def _update_episode(self, episode_id: int, **values: Any) -> None:
        with self._write() as conn:
            conn.execute(episodes_table.update().where(episodes_table.c.id == int(episode_id))
                         .values(**values))

    def _has_labels(self, episode_id: int) -> bool:
        """Whether any label or undo row was ever saved on the episode."""
        with self._read() as conn:
            return conn.execute(
                sa.select(labels_table.c.id).where(labels_table.c.episode_id == int(episode_id))
            ).first() is not None


def episode_row(metadata: dict[str, Any]) -> dict[str, Any]:
    """The row to store for an episode's fields: checked, typed, JSON encoded, uid and time
    filled in; LabelStoreError names a field it refuses."""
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


def decode_episode(row: dict[str, Any]) -> dict[str, Any]:
    """A stored episode row as a dict: suggestion and extras decoded, and the columns newer
    than a read-only store's schema present as None."""
    for column in episodes_table.c:
        row.setdefault(column.name, None)
    row["suggestion"] = json.loads(row["suggestion"]) if row.get("suggestion") else None
    row["extras"] = json.loads(row["extras"]) if row.get("extras") else {}
    return row


def read_results(url: str) -> pd.DataFrame:
    """The evaluation results of a store, opened read-only (what `tap report` and the pages
    that only read use): nothing is created or changed beside the database file."""
    store = ResultsStore(url, read_only=True)
    try:
        return store.results()
    finally:
        store.close()
