"""AppTest of pages/failures.py: empty store, then label, save-and-next and undo on a small
synthetic store (few-frame H.264 videos + constructed traces)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from streamlit.testing.v1 import AppTest

from tap_core.failures import queue
from tap_core.failures.label_export import export_json
from tap_core.failures.label_import import import_labels
from tap_core.store import LabelStore
from tap_core.views import labelling as views
from tap_core.workspace import mark_seeded
from tests.failure_fixtures import build_store

PAGE = str(Path(__file__).resolve().parents[2] / "pages" / "failures.py")


@pytest.fixture
def workspace(tmp_path, monkeypatch):
    ws = tmp_path / "ws"
    ws.mkdir()
    mark_seeded(ws)  # no fixtures copied in
    monkeypatch.setenv("TAP_WORKSPACE", str(ws))
    return ws


def _button(at: AppTest, label: str):
    return next(b for b in at.button if b.label == label)


def test_empty_store_shows_info(workspace):
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    assert not at.exception and not at.error
    assert any("no failure episodes yet" in i.value for i in at.info)
    assert (workspace / "results.db").is_file()


def test_label_save_next_and_undo(workspace):
    build_store(workspace)
    store = LabelStore(f"sqlite:///{workspace / 'results.db'}")
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    assert not at.exception and not at.error
    assert "fingers closed on the pepper" in at.info[0].value  # episode 1's suggestion
    # a policy the fixture detector cannot read: no forecast, and why, in one line
    assert any(c.value.startswith("No forecast: the fixture detector") for c in at.caption)
    # the suggestion is shown, never pre-selected: no choice is primary before a person picks
    assert not [b.label for b in at.button if b.proto.shortcut and b.proto.type == "primary"
                and b.label not in ("Save and next",)]
    assert not at.checkbox(key="onset:1").value  # no onset until the slider moves
    # the taxonomy in its fixed order, each with its number key as shortcut
    keys = [(b.label, b.proto.shortcut.upper()) for b in at.button if b.proto.shortcut]
    assert keys[:3] == [("Apply the suggestion", "A"), ("slip", "1"),
                        ("pre-grasp misalignment", "2")]
    assert [k for _, k in keys] == ["A", *"1234567890", "U", "S", "Z"]

    at.sidebar.text_input[0].input("ann").run()
    _button(at, "Save and next").click().run()  # nothing picked: nothing saved, and it says so
    assert store.labels(1) == [] and any("pick a label" in w.value for w in at.warning)
    at.slider[0].set_value(7).run()
    assert at.checkbox(key="onset:1").value  # moving the slider marks the onset
    _button(at, "pre-grasp misalignment").click().run()
    assert _button(at, "pre-grasp misalignment").proto.type == "primary"
    at.text_input(key="note:1").input("missed by 1 cm").run()
    _button(at, "Save and next").click().run()
    assert not at.exception and not at.error
    labels = store.labels(1)
    assert [
        (lab.annotator, lab.category, lab.subtype, lab.onset_frame, lab.note) for lab in labels
    ] == [("ann", "execution", "pre_grasp_misalignment", 7, "missed by 1 cm")]
    assert labels[0].suggestion_shown  # saved with the suggestion on screen, and it says so
    assert at.session_state.current_id == 2  # moved on to the next failure
    assert any("Saved" in s.value for s in at.success)

    _button(at, "Save and next").click().run()  # episode 2: nothing pre-selected, not saved
    assert store.labels(2) == [] and at.session_state.current_id == 2
    _button(at, "pre-grasp misalignment").click().run()
    _button(at, "Save and next").click().run()
    labels = store.labels(2)
    assert [(lab.subtype, lab.onset_frame) for lab in labels] == [("pre_grasp_misalignment", None)]
    assert at.session_state.current_id == 3

    _button(at, "Undo last save").click().run()
    assert store.labels(2) == [] and len(store.history(2)) == 2  # label + undo row
    assert at.session_state.current_id == 2
    _button(at, "Undo last save").click().run()
    assert store.labels(1) == [] and len(store.history(1)) == 2
    _button(at, "Undo last save").click().run()
    assert any("Nothing saved" in w.value for w in at.warning)
    assert not at.exception


def test_blind_labelling_hides_the_suggestion_and_records_it(workspace):
    """With the blind toggle the suggestion and its key are gone and the label records that it
    was not shown; without it, A picks the suggestion (saved only with S)."""
    build_store(workspace)
    store = LabelStore(f"sqlite:///{workspace / 'results.db'}")
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    at.sidebar.text_input[0].input("ann").run()
    _button(at, "Apply the suggestion").click().run()
    sugg = store.episode(1)["suggestion"]
    picked = [b.label for b in at.button if b.proto.type == "primary" and b.proto.shortcut
              and b.label != "Save and next"]
    assert len(picked) == 1 and store.labels(1) == []  # picked, not saved
    _button(at, "Save and next").click().run()
    (label,) = store.labels(1)
    assert (label.category, label.subtype, label.suggestion_shown) == (
        sugg["category"], sugg.get("subtype"), True)
    at.sidebar.toggle(key="blind").set_value(True).run()
    assert not any("Suggestion" in i.value for i in at.info)
    assert "Apply the suggestion" not in [b.label for b in at.button]
    _button(at, "slip").click().run()
    _button(at, "Save and next").click().run()
    (label,) = store.labels(2)
    assert (label.subtype, label.suggestion_shown) == ("slip", False)


def test_summary_with_two_annotators(workspace):
    store = build_store(workspace)
    for ep, (a, b) in enumerate([("wrong_object", "wrong_object"), ("freezing", "slip")], 1):
        store.add_label(ep, "ann", "semantic" if a != "slip" else "execution", a)
        store.add_label(ep, "bob", "semantic" if b != "slip" else "execution", b)
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    assert not at.exception and not at.error
    metrics = {m.label: m.value for m in at.metric}
    assert metrics["Disagreements to adjudicate"] == "1"
    assert "Annotators (Cohen's kappa)" in metrics
    assert len(at.get("download_button")) == 2


def test_a_group_labelled_only_unclear_draws_the_page_and_its_tabs(workspace):
    """One "unclear" label (one click by any annotator) used to break the page for everyone:
    its group has no execution / semantic share. The figure names it instead of drawing it."""
    store = build_store(workspace)
    store.add_label(1, "ann", "unclear")
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    assert not at.exception and not at.error
    assert len(at.get("download_button")) == 2  # the Import/export tab is drawn
    assert len(at.file_uploader) >= 1


def test_empty_store_imports_a_video_folder(workspace):
    from tests.failure_fixtures import write_video

    write_video(workspace / "robot" / "fail1.mp4")
    (workspace / "robot" / "broken.mp4").write_bytes(b"not an mp4 at all")
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    at.text_input(key="video_folder").input("robot").run()
    _button(at, "Import videos").click().run()
    assert not at.exception and not at.error
    assert any("1 videos imported" in w.value and "broken.mp4" in w.value for w in at.warning)
    assert at.slider[0].max == 5  # the imported 6-frame video is in the queue
    assert any("No simulator trace" in i.value for i in at.info)


def test_merge_another_annotators_file(workspace, tmp_path):
    store = build_store(workspace)
    other = LabelStore(f"sqlite:///{tmp_path / 'bob.db'}")
    import_labels(other, export_json(store))
    other.add_label(1, "bob", "semantic", "wrong_object")
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    at.file_uploader[0].set_value(
        ("bob.json", export_json(other).encode(), "application/json")
    ).run()
    _button(at, "Merge this file").click().run()
    assert any("Labels: 1 added" in s.value for s in at.success)
    _button(at, "Merge this file").click().run()  # the same file again adds nothing
    assert any("Labels: 0 added, 1 already present" in s.value for s in at.success)
    assert [(lab.annotator, lab.subtype) for lab in store.labels(1)] == [("bob", "wrong_object")]


def test_store_picker_lists_only_results_stores_and_writes_no_other_db(workspace, tmp_path):
    import hashlib
    import sqlite3

    build_store(workspace)
    LabelStore(f"sqlite:///{workspace / 'runs' / 'other.db'}").close()
    foreign = workspace / "notes.db"
    con = sqlite3.connect(foreign)
    con.execute("CREATE TABLE notes (x)")
    con.close()
    digest = hashlib.sha256(foreign.read_bytes()).hexdigest()
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    assert not at.exception and not at.error
    options = at.sidebar.selectbox[0].options
    assert any(o.endswith("runs/other.db") for o in options)
    assert not any(o.endswith("notes.db") for o in options)
    assert hashlib.sha256(foreign.read_bytes()).hexdigest() == digest


@pytest.mark.parametrize(("name", "data", "message"), [
    ("bad.csv", b"uid,seed\nx,seven\n", "bad.csv, row 2, field 'seed'"),
    ("bad.json", b'{"format": "tap-labels", "episodes": [3]}', "bad.json, episodes[0]"),
    ("latin.csv", "uid,note\nx,caf\u00e9\n".encode("latin-1"), "latin.csv is not UTF-8"),
])
def test_bad_upload_is_a_named_error_and_merges_nothing(workspace, name, data, message):
    store = build_store(workspace)
    before = export_json(store).split('"episodes"')[1]
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    at.file_uploader[0].set_value((name, data, "text/plain")).run()
    _button(at, "Merge this file").click().run()
    assert not at.exception
    assert any(message in e.value for e in at.error), [e.value for e in at.error]
    assert export_json(store).split('"episodes"')[1] == before


def test_mistyped_metadata_path_is_a_named_error(workspace):
    build_store(workspace)
    (workspace / "robot").mkdir()
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    at.text_input(key="video_folder").input("robot").run()
    at.text_input(key="video_meta").input("robot/meta.csv").run()
    _button(at, "Import videos").click().run()
    assert not at.exception
    assert any("meta.csv does not exist" in e.value for e in at.error)


def test_roles_decide_who_adjudicates_and_who_imports(workspace, monkeypatch):
    """roles.json: alice is an annotator, rita a reviewer, root an admin. An annotator sees no
    Adjudicate box, and a forged one is refused by name; a reviewer's adjudication is stored
    with her role; imports and exports are the admin's."""
    import json

    monkeypatch.delenv("TAP_AUTH", raising=False)
    store = build_store(workspace)
    (workspace / "roles.json").write_text(json.dumps({"admin": ["root"], "reviewer": ["rita"]}))
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    at.sidebar.text_input[0].input("alice").run()
    assert not at.exception and not at.error
    assert "adjudicate:1" not in [c.key for c in at.checkbox]
    assert any("Role: **annotator**" in c.value for c in at.sidebar.caption)
    assert any("may not import" in i.value for i in at.info)
    assert len(at.get("download_button")) == 0
    _button(at, "slip").click().run()
    at.session_state["adjudicate:1"] = True  # what a crafted request could send
    _button(at, "Save and next").click().run()
    assert any("alice (annotator) may not adjudicate" in e.value for e in at.error)
    assert store.labels(1) == []
    at.session_state["adjudicate:1"] = False
    _button(at, "slip").click().run()
    _button(at, "Save and next").click().run()
    (lab,) = store.labels(1)
    assert (lab.annotator, lab.role, lab.person_role) == ("alice", "annotator", "annotator")

    at = AppTest.from_file(PAGE, default_timeout=60).run()
    at.sidebar.text_input[0].input("rita").run()
    assert at.sidebar.radio[0].value == "disagree"  # a reviewer's queue: the disagreements
    at.sidebar.radio[0].set_value("all").run()
    assert "adjudicate:1" in [c.key for c in at.checkbox]
    at.checkbox(key="adjudicate:1").check().run()
    _button(at, "slip").click().run()
    _button(at, "Save and next").click().run()
    got = {(lab.annotator, lab.role, lab.person_role) for lab in store.labels(1)}
    assert ("rita", "adjudicator", "reviewer") in got
    assert store.verify().holds

    at = AppTest.from_file(PAGE, default_timeout=60).run()
    at.sidebar.text_input[0].input("root").run()
    assert len(at.get("download_button")) == 2 and not at.exception


def test_blind_hides_the_other_annotators_labels_and_survives_a_reload(workspace, monkeypatch):
    """bob labelled episode 1 with an onset. alice, blind, sees neither his label nor his onset
    (the table and the replay's overlay), and a reload with ?blind=1 stays blind; without blind
    his label shows."""
    monkeypatch.delenv("TAP_AUTH", raising=False)
    store = build_store(workspace)
    store.add_label(1, "bob", "semantic", "wrong_object", onset_frame=3, note="bob's note")
    seen_onsets = []
    import workbench.replay_panel as rp_panel

    real = rp_panel.replay_panel

    def spy(store_, ep, key, onset_frame=None):
        seen_onsets.append(onset_frame)
        return real(store_, ep, key=key, onset_frame=onset_frame)

    monkeypatch.setattr(rp_panel, "replay_panel", spy)
    at = AppTest.from_file(PAGE, default_timeout=60)
    at.query_params["blind"] = "1"
    at.query_params["annotator"] = "alice"
    at.run()
    assert not at.exception and at.sidebar.toggle(key="blind").value
    shown = " ".join(df.value.to_string() for df in at.dataframe)
    assert "bob's note" not in shown and "wrong_object" not in shown
    assert seen_onsets and seen_onsets[-1] is None
    at.sidebar.toggle(key="blind").set_value(False).run()
    assert any("bob's note" in df.value.to_string() for df in at.dataframe)
    assert seen_onsets[-1] == 3


def test_an_admin_fixes_gold_and_an_annotator_sees_only_their_own_accuracy(workspace,
                                                                         monkeypatch):
    import json

    monkeypatch.delenv("TAP_AUTH", raising=False)
    store = build_store(workspace)
    (workspace / "roles.json").write_text(json.dumps({"admin": ["root"]}))
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    at.sidebar.text_input[0].input("root").run()
    at.checkbox(key="gold:1").check().run()
    _button(at, "slip").click().run()
    _button(at, "Save and next").click().run()
    assert [(lab.annotator, lab.role) for lab in store.labels(1)] == [("root", "gold")]
    for name in ("alice", "bob"):
        store.add_label(1, name, "execution", "slip")
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    at.sidebar.text_input[0].input("alice").run()
    assert "gold:1" not in [c.key for c in at.checkbox]
    assert not any("root" in df.value.to_string() for df in at.dataframe)  # no gold answer
    quality = next(df.value for df in at.dataframe if "gold_accuracy" in df.value.columns)
    assert list(quality.annotator) == ["alice"] and quality.gold_accuracy.iloc[0] == 1.0


def test_an_onset_moved_and_saved_in_one_go_is_stored_and_said(workspace):
    """The slider moved for the first time and S pressed at once (both reach the server in
    one rerun): the label holds the slider's frame as its onset, and the message says so."""
    build_store(workspace)
    store = LabelStore(f"sqlite:///{workspace / 'results.db'}")
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    at.sidebar.text_input[0].input("ann").run()
    _button(at, "slip").click().run()
    at.slider[0].set_value(4)
    _button(at, "Save and next").click()
    at.run()
    (lab,) = store.labels(1)
    assert lab.onset_frame == 4
    assert any("onset at frame 4" in s.value for s in at.success)
    _button(at, "slip").click().run()  # episode 2: the box unticked by hand, no onset
    at.slider[0].set_value(3).run()
    at.checkbox(key="onset:2").uncheck().run()
    _button(at, "Save and next").click().run()
    assert store.labels(2)[0].onset_frame is None
    assert any("no onset" in s.value for s in at.success)


def test_a_refusal_stays_until_the_person_acts(workspace):
    """S with nothing picked says why; a rerun nobody asked for (a background render that
    finished) keeps the message, the next pick clears it."""
    build_store(workspace)
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    at.sidebar.text_input[0].input("ann").run()
    _button(at, "Save and next").click().run()
    assert any("pick a label" in w.value for w in at.warning)
    at.run()  # what a finished render's rerun does
    assert any("pick a label" in w.value for w in at.warning)
    _button(at, "slip").click().run()
    assert not any("pick a label" in w.value for w in at.warning)


def test_a_stale_unticked_onset_box_is_no_untick():
    """Drag and S at once: the slider's rerun ticks the onset box here, and the key's rerun
    arrives with the box as the browser last showed it, unticked. That is not the person
    unticking it: the onset stays. An untick of a box the browser showed ticked declines."""
    state = {"frame:1": 24, "onset:1": False}
    views.onset_drawn(state, 1)
    views.mark_onset(state, 1)  # the slider's callback
    state["onset:1"] = False  # the key's rerun: the box's old value, seen as a change
    views.onset_toggled(state, 1)
    assert state["onset:1"] and views.onset_of(state, 1) == 24
    views.onset_drawn(state, 1)  # drawn ticked; now the person unticks it
    state["onset:1"] = False
    views.onset_toggled(state, 1)
    assert views.onset_of(state, 1) is None


def test_the_replay_shows_the_forecast_and_the_queue_orders_by_it(workspace):
    """On the fixtures' store, a failure the fixture detector scored shows its forecast curve
    under the replay; ordered by forecast, the queue lists the highest scores first."""
    from tap_core.views import forecast
    from tap_core.workspace import FIXTURES

    shutil.copy2(FIXTURES / "results.db", workspace / "results.db")
    at = AppTest.from_file(PAGE, default_timeout=120).run()
    assert not at.exception and not at.error
    assert any(c.value.startswith("Forecast of the mlp detector") for c in at.caption)
    images = len(at.image)
    at.sidebar.radio(key="order").set_value("forecast").run()
    store = LabelStore(f"sqlite:///{workspace / 'results.db'}")
    listed = forecast.order_by_forecast(queue.failure_queue(store), store)
    episodes = next(s for s in at.selectbox if s.label == "Episode")
    assert listed.id.iloc[0] != queue.failure_queue(store).id[0]
    assert episodes.options == [queue.episode_title(e) for e in listed.to_dict("records")]
    assert len(at.image) == images and not at.exception
