"""Label files that tried to rewrite history (security, second pass, rows 1-3): the store's own
order decides what is current, an imported time is validated and only shown, names cannot pass
for other names, and imported records are bounded so that their exports import again."""

from __future__ import annotations

import json

import pytest

from tap_core.errors import LabelStoreError
from tap_core.failures.label_export import export_csv, export_json
from tap_core.failures.label_import import import_labels
from tap_core.store import NOTE_MAX, LabelStore, check_annotator


def doc(*history, **episode) -> str:
    rec = {"uid": "e1", "model": "tap", "success": False, "video": "videos/e1.mp4",
           "history": list(history), **episode}
    return json.dumps({"format": "tap-labels", "schema_version": 1, "episodes": [rec]})


def label(uid: str, created_at: str = "2026-01-01T00:00:00.000000Z", **fields) -> dict:
    return {"uid": uid, "annotator": "alice", "role": "annotator", "kind": "label",
            "category": "semantic", "subtype": "wrong_object", "created_at": created_at,
            **fields}


def current(store: LabelStore) -> tuple:
    (lab,) = store.labels(1)
    return lab.category, lab.subtype


def test_a_label_dated_in_the_far_future_is_refused_and_cannot_stay_current(store) -> None:
    far = label("u-far", created_at="9999-12-31T23:59:59.999999Z")
    with pytest.raises(LabelStoreError, match=r"'history\[0\]\.created_at'.*future"):
        import_labels(store, doc(far), name="alice.json")
    assert store.all_history() == []
    # an accepted old time: imported, then her own later label is current
    import_labels(store, doc(label("u-old")), name="alice.json")
    store.add_label(1, "alice", "execution", "slip")
    assert current(store) == ("execution", "slip")
    assert store.undo(1, "alice").uid == "u-old"  # her Undo reports what the page shows next
    assert current(store) == ("semantic", "wrong_object")


@pytest.mark.parametrize("when", ["zzzz", "", "2026-13-01T00:00:00Z", "tomorrow"])
def test_a_time_that_is_not_a_time_is_refused_by_field(store, when) -> None:
    with pytest.raises(LabelStoreError, match=r"created_at"):
        import_labels(store, doc(label("u1", created_at=when)), name="a.json")
    assert store.all_history() == []


def test_an_imported_time_is_kept_for_display_in_the_stores_form(store) -> None:
    import_labels(store, doc(label("u1", created_at="2026-01-01T01:00:00+01:00")),
                           name="a.json")
    (row,) = store.all_history()
    assert row.created_at == "2026-01-01T00:00:00.000000Z"


def test_an_imported_undo_reverts_only_the_label_it_names(store) -> None:
    """An undo of a label the store does not hold changes nothing; one of a label that is not
    her newest removes that label and leaves her newest current."""
    store.add_label(1, "alice", "execution", "slip")
    mine = store.labels(1)[0].uid
    stray = {"uid": "u-undo", "annotator": "alice", "role": "annotator", "kind": "undo",
             "note": "undo of label not-a-stored-uid", "created_at": "2026-01-01T00:00:00Z"}
    import_labels(store, doc(stray), name="alice.json")
    assert current(store) == ("execution", "slip")
    import_labels(store, doc(label("u-old")), name="alice.json")
    assert current(store) == ("semantic", "wrong_object")  # imported later: current
    undo_old = {**stray, "uid": "u-undo-2", "note": "undo of label u-old"}
    import_labels(store, doc(undo_old), name="alice.json")
    assert store.labels(1)[0].uid == mine


@pytest.mark.parametrize("name", ["alice\u202e", "ali\u200bce", "bob\x00", "\u0430lice",
                                  "al\u0456ce", "a\tb"])
def test_names_that_pass_for_others_are_refused(store, name) -> None:
    with pytest.raises(LabelStoreError, match="annotator name"):
        check_annotator(name)
    with pytest.raises(LabelStoreError, match="annotator name"):
        store.add_label(1, name, "semantic", "wrong_object")
    with pytest.raises(LabelStoreError, match="annotator name|annotator': contains a NUL"):
        import_labels(store, doc(label("u1", annotator=name)), name="a.json")
    assert store.all_history() == []


@pytest.mark.parametrize(("raw", "stored"), [("  alice\n", "alice"), ("ｂｏｂ", "bob"),
                                             ("алиса", "алиса"), ("山田はなこ", "山田はなこ"),
                                             ("Zoë O'Neil", "Zoë O'Neil")])
def test_names_are_stored_normalized(store, raw, stored) -> None:
    assert check_annotator(raw) == stored
    store.add_label(1, raw, "semantic", "wrong_object")
    assert store.labels(1)[0].annotator == stored


def test_imported_records_are_bounded(store) -> None:
    big = "x" * (NOTE_MAX + 1)
    with pytest.raises(LabelStoreError, match=r"'history\[0\]\.note'.*longer than 10000"):
        import_labels(store, doc(label("u1", note=big)), name="a.json")
    with pytest.raises(LabelStoreError, match=r"'instruction'.*longer than 1000"):
        import_labels(store, doc(instruction="y" * 10_000, uid="e2"), name="a.json")
    for field in ("note", "annotator"):
        with pytest.raises(LabelStoreError, match="NUL|U\\+0000"):
            import_labels(store, doc(label("u1", **{field: "a\x00b"})), name="a.json")
    with pytest.raises(LabelStoreError, match="NUL"):
        import_labels(store, doc(instruction="put\x00it", uid="e2"), name="a.json")
    with pytest.raises(LabelStoreError, match="control character"):
        store.add_label(1, "alice", "semantic", "wrong_object", note="a\x07b")
    assert store.all_history() == [] and len(store.episodes()) == 1


def test_an_unclosed_csv_quote_is_refused(store) -> None:
    with pytest.raises(LabelStoreError, match=r"a\.csv.*not a readable CSV"):
        import_labels(store, 'uid,model\n"u1,m\n', "csv", name="a.csv")
    assert len(store.episodes()) == 1


def test_what_is_stored_exports_and_imports_again(store, tmp_path) -> None:
    """A note at the bound with newlines and tabs, an imported time and a normalized name
    survive both exports into a fresh store."""
    note = ("line\tone\n" * 1000)[:NOTE_MAX]
    import_labels(store, doc(label("u1", note=note, annotator="ｂｏｂ")), name="a.json")
    for kind, text in (("json", export_json(store)), ("csv", export_csv(store))):
        fresh = LabelStore(f"sqlite:///{tmp_path / f'{kind}.db'}")
        import_labels(fresh, text, kind, name=f"export.{kind}")
        (lab,) = fresh.labels()
        assert (lab.annotator, lab.note) == ("bob", note)
        assert lab.created_at == "2026-01-01T00:00:00.000000Z"
        fresh.close()
