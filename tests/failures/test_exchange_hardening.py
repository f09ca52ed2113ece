"""Bad label files get a named error (file, row, field) and change nothing; a merge is one
transaction; random input either parses or raises TapError; media paths stay in the workspace."""

from __future__ import annotations

import csv
import io
import json
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tap_core.errors import DataError, LabelStoreError, TapError
from tap_core.failures import queue as labelling
from tap_core.failures.label_export import (
    EPISODE_EXPORT,
    FORMULA_STARTS,
    LABEL_EXPORT,
    export_csv,
    export_json,
)
from tap_core.failures.label_import import import_labels, parse_labels
from tap_core.failures.video_import import import_videos
from tap_core.store import NOTE_MAX, LabelStore

HEADER = "uid,source,model,seed,extras,ann.category,ann.subtype\n"


def snapshot(store: LabelStore) -> str:
    """Everything stored, as text: equal snapshots mean nothing was written."""
    return export_json(store).split('"episodes"', 1)[1]


def _doc(*episodes, **top) -> str:
    return json.dumps({"format": "tap-labels", "schema_version": 1, "episodes": list(episodes),
                       **top})


BAD_FILES = [  # (file name, content, what the message must name)
    ("a.csv", HEADER + "e2,sim,tap,seven,{},,\n", ["a.csv", "row 2", "'seed'", "whole number"]),
    ("b.csv", HEADER + "e2,sim,tap,1,{oops,,\n", ["b.csv", "row 2", "'extras'", "not JSON"]),
    ("c.json", _doc(schema_version="1"), ["c.json", "'schema_version'", "whole number"]),
    ("d.json", _doc({"uid": "e2"}, 5), ["d.json", "episodes[1]", "must be an object"]),
    ("e.csv", HEADER + "e2,sim,tap,1,{},execution,teleport\n",
     ["e.csv", "row 2", "ann.", "teleport"]),
    ("f.json", _doc({"uid": "e2", "video": "../../etc/passwd"}),
     ["f.json", "episodes[0]", "'video'", "must not contain '..'"]),
    ("g.json", _doc({"uid": "e2", "trace": "/etc/passwd"}), ["g.json", "'trace'", "relative"]),
    ("h.json", _doc({"uid": "e2", "seed": 1.5}), ["h.json", "'seed'", "whole number"]),
    ("i.json", _doc({"uid": "e2", "history": [{"annotator": "bob", "category": "semantic",
                                               "confidence": 3}]}),
     ["i.json", "history[0].confidence", "[0, 1]"]),
    ("j.json", _doc({"uid": "e2", "extras": json.loads('{"a":' * 500 + '1' + '}' * 500)}),
     ["j.json", "'extras'", "nested deeper than 16"]),
    ("k.json", '{"episodes": ' + "[" * 100_000 + "]" * 100_000 + "}", ["k.json"]),
]


@pytest.mark.parametrize(("name", "text", "named"), BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_file_gets_a_named_error_and_changes_nothing(store, name, text, named):
    before = snapshot(store)
    with pytest.raises(LabelStoreError) as err:
        import_labels(store, text, name=name)
    for part in named:
        assert part in str(err.value), (part, str(err.value))
    assert snapshot(store) == before


def test_upload_that_is_not_utf8_is_named(store):
    with pytest.raises(LabelStoreError, match=r"bob\.csv is not UTF-8 text \(byte 4"):
        import_labels(store, b"uid,\xff\xfe", "csv", name="bob.csv")


def test_merge_is_one_transaction(store, monkeypatch):
    """The first record merges, the store refuses the second: nothing of the file stays."""
    def label(uid):
        return {"uid": uid, "annotator": "bob", "category": "semantic",
                "created_at": f"2024-01-01T00:00:0{uid[-1]}Z"}

    doc = _doc({"uid": "e9", "model": "bc", "history": [label("l1")]},
               {"uid": "e8", "model": "bc", "seed": 8, "history": [label("l2")]})
    real = store.insert_history

    def refuse_second(ep_id, lab, imported_by=None):
        if lab["uid"] == "l2":
            raise LabelStoreError("refused for the test")
        return real(ep_id, lab, imported_by=imported_by)

    monkeypatch.setattr(store, "insert_history", refuse_second)
    before = snapshot(store)
    with pytest.raises(LabelStoreError, match=r"x.json, episodes\[1\].*nothing of x.json was"):
        import_labels(store, doc, name="x.json")
    assert snapshot(store) == before and store.episode_by_uid("e9") is None
    monkeypatch.setattr(store, "insert_history", real)
    rep = import_labels(store, doc, name="x.json")
    assert (rep.episodes_added, rep.labels_added) == (2, 2)


def test_metadata_csv_errors_are_named(store, tmp_path):
    folder = tmp_path / "ws" / "robot"
    folder.mkdir()
    with pytest.raises(LabelStoreError, match="metadata CSV .*nope.csv does not exist"):
        import_videos(store, folder, tmp_path / "ws" / "out", folder / "nope.csv")
    bad = folder / "meta.csv"
    bad.write_text("file,seed\nfail1.mp4,abc\n")
    with pytest.raises(LabelStoreError, match=r"meta.csv, row 2, field 'seed'"):
        import_videos(store, folder, tmp_path / "ws" / "out", bad)


# ---- media paths -------------------------------------------------------------------------


def test_media_paths_outside_the_workspace_are_refused(store, tmp_path):
    ws = tmp_path / "ws"
    secret = tmp_path / "secret.mp4"
    secret.write_bytes(b"private")
    (ws / "videos").mkdir()
    (ws / "videos" / "ok.mp4").write_bytes(b"ok")
    os.symlink(secret, ws / "videos" / "link.mp4")
    assert labelling.resolve_media(store, "videos/ok.mp4") == (ws / "videos" / "ok.mp4")
    for rel in ("../secret.mp4", str(secret), "videos/link.mp4"):
        with pytest.raises(DataError, match="outside the workspace"):
            labelling.resolve_media(store, rel)


def test_video_import_skips_symlinks_leading_out_of_the_folder(store, tmp_path):
    folder = tmp_path / "ws" / "robot"
    folder.mkdir()
    outside = tmp_path / "elsewhere.mp4"
    outside.write_bytes(b"x")
    os.symlink(outside, folder / "link.mp4")
    rep = import_videos(store, folder, tmp_path / "ws" / "out")
    assert rep.imported == [] and "outside the imported folder" in rep.skipped[0][1]


# ---- property tests: parse or TapError, never anything else, never a write ---------------

_value = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner,
                                                                max_size=3),
    max_leaves=8,
)
_field = st.sampled_from([*EPISODE_EXPORT, "history", "labels", "adjudicated"])
_label = st.dictionaries(st.sampled_from([*LABEL_EXPORT, "x"]), _value, max_size=6)
_episode = st.dictionaries(_field, _value | st.lists(_label, max_size=2), max_size=8)
_json_doc = st.builds(
    lambda eps, version: json.dumps({"format": "tap-labels", "schema_version": version,
                                     "episodes": eps}),
    st.lists(_episode | _value, max_size=3), st.integers(-2, 2) | _value)
_cells = st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=12)
_csv_doc = st.builds(
    lambda cols, rows: "\n".join([",".join(cols), *(",".join(r) for r in rows)]),
    st.lists(st.sampled_from(["uid", "seed", "trial", "success", "extras", "video",
                              "a.category", "a.subtype", "a.onset_frame", "a.confidence",
                              "adjudicated.category", "adjudicated.by"]), min_size=1,
             max_size=6),
    st.lists(st.lists(_cells, max_size=7), max_size=3))

PROPERTY = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@PROPERTY
@given(text=_json_doc | _csv_doc | st.text(max_size=40) | st.binary(max_size=40))
def test_random_label_files_parse_or_raise_tap_error(store, text):
    before = snapshot(store)
    try:
        parse_labels(text)
    except TapError:
        pass
    assert snapshot(store) == before  # parsing never writes
    try:
        import_labels(store, text, name="random")
    except TapError:
        assert snapshot(store) == before  # a refused file changed nothing


def test_csv_export_neutralises_formulas_and_reads_them_back(store, tmp_path):
    """OWASP's CSV injection: a cell (or an annotator's name in a header) that starts with =, +,
    -, @, tab or CR is written with a leading quote, and the import gives back the text."""
    evil = ["=cmd|' /C calc'!A0", '=HYPERLINK("http://x","y")', "+1", "-2", "@SUM(A1)",
            "\tx", "'quoted", "plain"]
    for i, note in enumerate(evil):
        ep = store.add_episode(uid=f"x{i}", model=note, success=False)
        store.add_label(ep, "=evil", "execution", note=note)
    text = export_csv(store)
    rows = list(csv.reader(io.StringIO(text)))
    cells = [c for row in rows for c in row]
    assert not [c for c in cells if c.startswith(FORMULA_STARTS)]
    assert "'=evil.note" in rows[0]
    fresh = LabelStore(f"sqlite:///{tmp_path / 'fresh.db'}")
    import_labels(fresh, text, "csv", "labels.csv")
    back = {e["uid"]: e for e in fresh.episodes()}
    for i, note in enumerate(evil):
        (label,) = fresh.labels(back[f"x{i}"]["id"])
        assert (label.note, label.annotator, back[f"x{i}"]["model"]) == (note, "=evil", note)


def test_a_note_has_a_stated_maximum_that_the_csv_round_trip_covers(store, tmp_path):
    ep = store.add_episode(uid="long", success=False)
    with pytest.raises(LabelStoreError, match=f"at most {NOTE_MAX}"):
        store.add_label(ep, "ann", "semantic", note="x" * (NOTE_MAX + 1))
    store.add_label(ep, "ann", "semantic", note="x" * NOTE_MAX)
    fresh = LabelStore(f"sqlite:///{tmp_path / 'fresh.db'}")
    import_labels(fresh, export_csv(store), "csv", "labels.csv")
    (episode,) = [e for e in fresh.episodes() if e["uid"] == "long"]
    assert fresh.labels(episode["id"])[0].note == "x" * NOTE_MAX
