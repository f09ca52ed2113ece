"""Hypothesis over what arrives from elsewhere (security, second pass): label records (JSON and
CSV), dataset zip members and policy-spec options. Each test states what a valid input imports
or parses as, and that an invalid one is refused by name with nothing stored or left behind."""

from __future__ import annotations

import io
import json
import string
import zipfile
from datetime import datetime, timedelta, timezone
from pathlib import PurePosixPath

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tap_core.data.lerobot import unpack_dataset_zip
from tap_core.errors import ConfigError, DataError, LabelStoreError
from tap_core.failures.label_export import export_csv, export_json
from tap_core.failures.label_import import import_labels
from tap_core.policies.spec import PolicyRef
from tap_core.store import LabelStore
from tap_core.taxonomy import SUBTYPES

FUZZ = settings(max_examples=40, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])
NAMES = st.sampled_from(["alice", "bob", "Zoë", "алиса", "山田"])
PAST = datetime(2020, 1, 1, tzinfo=timezone.utc)
NOTE = st.text(st.characters(blacklist_categories=("Cc", "Cs"), blacklist_characters="\x00")
               | st.sampled_from("\n\t"), max_size=60)


@st.composite
def labels(draw) -> dict:
    category = draw(st.sampled_from(sorted(SUBTYPES)))
    subtypes = SUBTYPES[category]
    when = PAST + timedelta(seconds=draw(st.integers(0, 10**8)))
    return {"uid": draw(st.uuids()).hex, "annotator": draw(NAMES), "role": "annotator",
            "kind": "label", "category": category,
            "subtype": draw(st.sampled_from(subtypes)) if subtypes else None,
            "onset_frame": draw(st.none() | st.integers(0, 500)),
            "confidence": draw(st.none() | st.floats(0, 1)),
            "note": draw(NOTE), "created_at": when.strftime("%Y-%m-%dT%H:%M:%S.%fZ")}


def _doc(history: list[dict]) -> str:
    rec = {"uid": "e1", "model": "tap", "success": False, "video": "videos/e1.mp4",
           "history": history}
    return json.dumps({"format": "tap-labels", "schema_version": 1, "episodes": [rec]})


def _fresh(tmp_path_factory) -> LabelStore:
    return LabelStore(f"sqlite:///{tmp_path_factory.mktemp('store') / 'results.db'}")


def _current(store: LabelStore) -> dict[str, tuple]:
    return {lab.annotator: (lab.category, lab.subtype, lab.onset_frame, lab.note)
            for lab in store.labels()}


@FUZZ
@given(history=st.lists(labels(), min_size=1, max_size=6, unique_by=lambda lab: lab["uid"]))
def test_valid_label_records_import_as_the_files_last_label_per_annotator(tmp_path_factory,
                                                                         history):
    """Whatever the times say, each annotator's current label is her last one in the file;
    both exports import again to the same current labels."""
    store = _fresh(tmp_path_factory)
    import_labels(store, _doc(history), name="f.json")
    want = {lab["annotator"]: (lab["category"], lab["subtype"], lab["onset_frame"], lab["note"])
            for lab in history}
    assert _current(store) == want
    for kind, text in (("json", export_json(store)), ("csv", export_csv(store))):
        again = _fresh(tmp_path_factory)
        import_labels(again, text, kind, name=f"export.{kind}")
        assert _current(again) == want
        again.close()
    store.close()


BAD = [("annotator", "a\u202eb"), ("annotator", "\u0430lice"), ("annotator", ""),
       ("created_at", "9999-01-01T00:00:00Z"), ("created_at", "zzzz"),
       ("category", "teleport"), ("onset_frame", -1), ("confidence", 2.0),
       ("note", "x" * 10_001), ("kind", "erase"), ("role", "admin")]


@FUZZ
@given(history=st.lists(labels(), min_size=1, max_size=4, unique_by=lambda lab: lab["uid"]),
       where=st.integers(0, 3), bad=st.sampled_from(BAD))
def test_one_bad_field_anywhere_merges_nothing(tmp_path_factory, history, where, bad):
    store = _fresh(tmp_path_factory)
    field, value = bad
    history[where % len(history)][field] = value
    with pytest.raises(LabelStoreError, match=field if field != "category" else "category"):
        import_labels(store, _doc(history), name="f.json")
    assert store.all_history() == [] and store.episodes() == []
    store.close()


MEMBER = st.text(string.ascii_letters + string.digits + "._-/\\:", min_size=1, max_size=20)


@FUZZ
@given(extra=st.lists(MEMBER, max_size=5, unique=True))
def test_a_zip_unpacks_exactly_its_members_inside_or_nothing(tmp_path_factory, extra):
    """Members beside d/meta/info.json: a zip whose every member lies inside d/ unpacks to
    exactly those files under incoming/up; any other is refused and leaves incoming/ empty."""
    info = json.dumps({"codebase_version": "v3.0", "fps": 5, "features": {},
                       "data_path": "data/x.parquet"}).encode()
    buf = io.BytesIO()
    names = ["d/meta/info.json", *(f"d/{m}" if i % 2 == 0 else m for i, m in enumerate(extra))]
    with zipfile.ZipFile(buf, "w") as z:
        for name in dict.fromkeys(names):
            z.writestr(name, info if name == "d/meta/info.json" else b"x")
    dest = tmp_path_factory.mktemp("ws") / "incoming"
    try:
        folder = unpack_dataset_zip(buf.getvalue(), dest, "up")
    except DataError:
        assert not dest.exists() or list(dest.iterdir()) == []
        return
    written = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    inside = sorted(str(PurePosixPath(n).relative_to("d")) for n in dict.fromkeys(names)
                    if not n.endswith("/"))
    assert written == inside
    assert [p.name for p in dest.iterdir()] == ["up"]


KEY = st.text(string.ascii_lowercase + "_", min_size=1, max_size=8)
VALUE = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
                max_size=20)


@FUZZ
@given(options=st.dictionaries(KEY.filter(lambda k: k != "fast"), VALUE, max_size=4))
def test_spec_options_print_and_parse_back_as_the_same_values(options):
    """Any option value, '&', '=', '%' and '#' included, prints so that it parses back as
    itself: no value can smuggle in another option."""
    ref = PolicyRef("tap", "checkpoints/a", options)
    back = PolicyRef.parse(str(ref))
    assert back.options == options and back.path == "checkpoints/a"


@FUZZ
@given(query=st.text(string.ascii_letters + "=&%?#;", max_size=20))
def test_any_query_parses_to_its_pairs_or_is_refused_by_name(query):
    try:
        ref = PolicyRef.parse(f"tap:checkpoints/a?{query}")
    except ConfigError as err:
        assert "policy spec" in str(err)
        return
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in ref.options.items())
    assert PolicyRef.parse(str(ref)) == ref
