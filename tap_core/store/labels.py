"""The failure labels, an append-only log: relabelling adds a row, undo adds an undo row,
nothing is overwritten. The current label of an annotator is what replaying the log leaves, in
the store's own order (row ids): a label's `created_at` is shown, never used to order, so an
imported time cannot make a label current for good."""

from __future__ import annotations

import re
import unicodedata
import uuid
from dataclasses import asdict, dataclass
from typing import Any

import sqlalchemy as sa

from tap_core import taxonomy
from tap_core.errors import LabelStoreError
from tap_core.store import chain
from tap_core.store.engine import Database
from tap_core.store.schema import (
    ANNOTATOR_MAX,
    LABEL_FIELDS,
    NOTE_MAX,
    PERSON_ROLES,
    RESERVED_NAMES,
    ROLES,
    check_time,
    episodes_table,
    labels_table,
    now_iso,
)

UNDO_NOTE = "undo of label {uid}"  # an undo row names the label it reverts
_UNDONE = re.compile(r"undo of label (\S+)$")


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
    person_role: str | None = None  # the labeller's role (annotator / reviewer / admin)
    imported_by: str | None = None  # who imported it from another store (None: saved here)
    prev_hash: str | None = None  # the chain (tap_core.store.chain)
    row_hash: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (for export and DataFrames)."""
        return asdict(self)


class LabelLog(Database):
    """The label rows of a store: append a label or an undo, read the history and the labels
    now current."""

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
        person_role: str | None = None,
    ) -> int:
        """Append a label (the annotator's current label becomes this one); returns its id.
        `suggestion_shown` records whether the automatic suggestion was on screen (agreement
        with the suggestion is measured on the labels made without it)."""
        taxonomy.validate(category, subtype)
        annotator = check_annotator(annotator)
        if role not in ROLES:
            raise LabelStoreError(f"role {role!r} is not one of {', '.join(ROLES)}")
        if confidence is not None and not 0.0 <= float(confidence) <= 1.0:
            raise LabelStoreError(f"confidence {confidence} must lie in [0, 1]")
        if onset_frame is not None and int(onset_frame) < 0:
            raise LabelStoreError(f"onset_frame {onset_frame} must be >= 0")
        note = check_note(note)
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
            created_at=check_time(created_at) if created_at else now_iso(),
            suggestion_shown=None if suggestion_shown is None else bool(suggestion_shown),
            person_role=check_person_role(person_role),
        )
        with self._write() as conn:
            self._require_episode(conn, episode_id)
            return chain.append(conn, row)

    def undo(self, episode_id: int, annotator: str, role: str = "annotator",
             person_role: str | None = None) -> Label | None:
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
            chain.append(conn, dict(
                uid=str(uuid.uuid4()),
                episode_id=int(episode_id),
                annotator=annotator,
                role=role,
                kind="undo",
                note=UNDO_NOTE.format(uid=stack[-1].uid),
                created_at=now_iso(),
                person_role=check_person_role(person_role),
            ))
        return stack[-2] if len(stack) > 1 else None

    def history(self, episode_id: int) -> list[Label]:
        """Every label and undo ever saved on the episode, oldest first."""
        with self._read() as conn:
            return self._history(conn, episode_id)

    def all_history(self) -> list[Label]:
        """Every label and undo row in the store, oldest first."""
        with self._read() as conn:
            rows = conn.execute(
                sa.select(*self._label_cols).order_by(labels_table.c.id)
            )
            return [Label(**r._asdict()) for r in rows]

    def labels(self, episode_id: int | None = None) -> list[Label]:
        """Current labels: for each episode, annotator and role, the latest label not undone."""
        rows = self.history(episode_id) if episode_id is not None else self.all_history()
        stacks: dict[tuple[int, str, str], list[Label]] = {}
        for r in rows:
            _replay(stacks.setdefault((r.episode_id, r.annotator, r.role), []), r)
        return sorted((s[-1] for s in stacks.values() if s), key=lambda lab: lab.id)

    def label_uids(self) -> set[str]:
        """The uids of every stored label and undo row (to merge imports without duplicates)."""
        with self._read() as conn:
            return set(conn.execute(sa.select(labels_table.c.uid)).scalars())

    def insert_history(self, episode_id: int, label: dict[str, Any],
                       imported_by: str | None = None) -> bool:
        """Insert a label or undo row exported from another store, keeping its uid, time and
        annotator (the file's identity), marked as imported by `imported_by`; False (and
        nothing written) when that uid is already stored."""
        if label.get("kind", "label") == "label":
            taxonomy.validate(label["category"], label.get("subtype"))
        row = {k: label.get(k) for k in LABEL_FIELDS}
        row["note"] = row["note"] or ""
        row["role"] = row["role"] or "annotator"
        row["kind"] = row["kind"] or "label"
        row["annotator"] = check_annotator(row["annotator"])
        row["note"] = check_note(row["note"])
        row["created_at"] = check_time(row["created_at"]) if row["created_at"] else now_iso()
        if row["kind"] not in ("label", "undo"):
            raise LabelStoreError(f"kind {row['kind']!r} is not label or undo")
        with self._write() as conn:
            exists = conn.execute(
                sa.select(labels_table.c.id).where(labels_table.c.uid == row["uid"])
            ).first()
            if exists:
                return False
            self._require_episode(conn, episode_id)
            chain.append(conn, {**row, "episode_id": int(episode_id), "imported_by":
                                check_annotator(imported_by) if imported_by else None})
        return True

    def verify(self) -> chain.Verdict:
        """Check the label log's hash chain (`tap labels verify`)."""
        with self._read() as conn:
            return chain.verify(conn)

    def _history(self, conn: sa.Connection, episode_id: int) -> list[Label]:
        rows = conn.execute(
            sa.select(*self._label_cols)
            .where(labels_table.c.episode_id == int(episode_id))
            .order_by(labels_table.c.id)
        )
        return [Label(**r._asdict()) for r in rows]

    def _require_episode(self, conn: sa.Connection, episode_id: int) -> None:
        found = conn.execute(
            sa.select(episodes_table.c.id).where(episodes_table.c.id == int(episode_id))
        ).first()
        if found is None:
            raise LabelStoreError(f"no episode with id {episode_id} in {self._safe_url()}")


def _replay(stack: list[Label], row: Label) -> None:
    """One row of an annotator's history: a label pushes; an undo removes the label it names
    (a row the store wrote names the top), or pops when it names none."""
    if row.kind == "label":
        stack.append(row)
        return
    named = _UNDONE.match(row.note or "")
    if named is None:
        if stack:
            stack.pop()
        return
    for i in range(len(stack) - 1, -1, -1):
        if stack[i].uid == named.group(1):
            del stack[i]
            return


def _current_stack(rows: list[Label], annotator: str, role: str) -> list[Label]:
    """Replay one annotator's history (see _replay)."""
    stack: list[Label] = []
    for r in rows:
        if r.annotator == annotator and r.role == role:
            _replay(stack, r)
    return stack


def check_annotator(name: str) -> str:
    """The annotator name as stored: NFKC-normalized and trimmed. LabelStoreError when it is
    empty, too long or reserved, holds a control, format or bidi character, or mixes scripts
    (a Cyrillic а in a Latin name), so that one name cannot pass for another."""
    if not isinstance(name, str):
        raise LabelStoreError(f"annotator name {name!r} is not text")
    name = unicodedata.normalize("NFKC", name).strip()
    if not name or len(name) > ANNOTATOR_MAX:
        raise LabelStoreError(f"annotator name {name!r} must be 1 to {ANNOTATOR_MAX} characters")
    odd = [c for c in name if unicodedata.category(c)[0] in "CZ" and c != " "]
    if odd:
        raise LabelStoreError(f"annotator name {name!r} holds a control, format or bidi "
                              f"character (U+{ord(odd[0]):04X}); use letters, digits and "
                              "punctuation")
    scripts = sorted({_script(c) for c in name if c.isalpha()})
    if len(scripts) > 1:
        raise LabelStoreError(f"annotator name {name!r} mixes scripts ({', '.join(scripts)}); "
                              "a name is written in one script")
    if name in RESERVED_NAMES:  # would collide with the CSV export's column groups
        raise LabelStoreError(f"annotator name {name!r} is reserved; pick another name")
    return name


def _script(letter: str) -> str:
    """The script of a letter, from its Unicode name (LATIN, CYRILLIC, GREEK, CJK, ...)."""
    script = unicodedata.name(letter, "UNKNOWN").split(" ")[0]
    return "CJK" if script in ("HIRAGANA", "KATAKANA") else script  # Japanese mixes these


def check_person_role(role: str | None) -> str | None:
    """A labeller's role as stored (None: unknown)."""
    if role is not None and role not in PERSON_ROLES:
        raise LabelStoreError(f"person role {role!r} is not one of {', '.join(PERSON_ROLES)}")
    return role


def check_note(note: str | None) -> str:
    """A label's note: at most NOTE_MAX characters, no NUL or other control character but
    newlines and tabs."""
    note = note or ""
    if not isinstance(note, str):
        raise LabelStoreError(f"the note {note!r} is not text")
    if len(note) > NOTE_MAX:
        raise LabelStoreError(f"the note has {len(note)} characters; a note holds at most "
                              f"{NOTE_MAX}")
    bad = next((c for c in note if unicodedata.category(c) == "Cc" and c not in "\n\t\r"),
               None)
    if bad is not None:
        raise LabelStoreError(f"the note holds the control character U+{ord(bad):04X}")
    return note
