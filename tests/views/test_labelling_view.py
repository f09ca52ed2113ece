"""tap_core.views.labelling: what the Failure labelling page stores and shows, computed from
its widget values."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from tap_core.identity import Actor, PermissionRefused
from tap_core.store import Label, LabelStore
from tap_core.taxonomy import CHOICES
from tap_core.views import labelling as views


@pytest.fixture
def store(tmp_path):
    s = LabelStore(f"sqlite:///{tmp_path / 'results.db'}")
    for uid, model, task in (("a", "tap", "carrot"), ("b", "bc", "carrot"), ("c", "tap", "")):
        s.add_episode(uid=uid, model=model, task=task, scenario="standard", success=False)
    s.add_episode(uid="ok", model="zzz", task="pumpkin", scenario="light", success=True)
    yield s
    s.close()


def label(annotator: str, onset: int | None, category="execution", subtype="slip") -> Label:
    return Label(id=0, uid="u", episode_id=1, annotator=annotator, role="annotator",
                 kind="label", category=category, subtype=subtype, onset_frame=onset,
                 confidence=1.0, note="n", created_at="2026-01-01")


def test_the_onset_is_the_sliders_frame_when_ticked_or_moved_and_not_declined():
    assert views.onset_of({"frame:3": 7, "onset:3": True}, 3) == 7
    assert views.onset_of({"frame:3": 7}, 3) == 7  # moved, callback not yet run
    assert views.onset_of({"frame:3": 7, "onset_declined:3": True}, 3) is None
    assert views.onset_of({"frame:3": 0}, 3) is None  # on its first frame, unticked
    assert views.onset_of({"frame:3": 0, "onset:3": True}, 3) == 0
    assert views.onset_of({}, 3) is None


def test_the_role_a_save_stores_follows_the_ticked_boxes():
    assert views.label_role({}, 1) == "annotator"
    assert views.label_role({"adjudicate:1": True}, 1) == "adjudicator"
    assert views.label_role({"adjudicate:1": True, "gold:1": True}, 1) == "gold"


def test_filters_list_each_failures_values_once_and_sorted(store):
    assert views.filter_options(store) == {"model": ["bc", "tap"], "task": ["carrot"],
                                           "scenario": ["standard"]}


def test_a_save_stores_the_controls_values_and_an_undo_takes_it_back(store):
    ann = Actor("ann", "annotator", False, "local")
    state = {"choice:1": 0, "frame:1": 4, "note:1": "slipped", "conf:1": 0.5,
             "sugg_shown:1": True}
    saved = views.save_label(store, ann, 1, state)
    assert (saved.choice, saved.onset, saved.role) == (CHOICES[0], 4, "annotator")
    assert saved.message(1) == f"Saved {CHOICES[0].title[2:]} for episode 1 (onset at frame 4)."
    (stored,) = store.labels(1)
    assert (stored.annotator, stored.category, stored.subtype, stored.onset_frame, stored.note,
            stored.confidence) == ("ann", CHOICES[0].category, CHOICES[0].subtype, 4,
                                   "slipped", 0.5)
    assert views.undo_last(store, ann, 1, "ann", "annotator") == (
        "Undone: episode 1 now has no label from ann.")
    assert store.labels(1) == []


def test_an_annotator_may_not_store_gold(store):
    ann = Actor("ann", "annotator", False, "local")
    with pytest.raises(PermissionRefused):
        views.save_label(store, ann, 1, {"choice:1": 0, "gold:1": True})
    assert store.labels(1) == []


def test_the_queue_place_keeps_the_current_episode_else_the_next_after_it():
    assert views.queue_place([2, 5, 9], 5) == (5, 1, 9)
    assert views.queue_place([2, 5, 9], 9) == (9, 2, None)
    assert views.queue_place([2, 5, 9], 6) == (9, 2, None)  # 6 was labelled away: the next
    assert views.queue_place([2, 5, 9], 10) == (2, 0, 5)  # past the end: the first
    assert views.queue_place([2, 5, 9], None) == (2, 0, 5)


def test_the_overlay_draws_the_latest_visible_onset():
    assert views.shown_onset([label("a", 3), label("b", None), label("c", 8)]) == 8
    assert views.shown_onset([label("a", 3), label("b", None)]) == 3
    assert views.shown_onset([]) is None


def test_the_slider_spans_the_traces_steps_and_one_else_the_videos_frames():
    assert views.frame_total(SimpleNamespace(num_steps=20), 99) == 21
    assert views.frame_total(None, 12) == 12


def test_the_labels_table_lists_each_label_as_the_page_shows_it():
    table = views.labels_table([label("a", 3), label("b", None, "unclear", None)])
    assert list(table.columns) == ["annotator", "role", "onset", "label", "note"]
    assert list(table.label) == ["execution/slip", "unclear/"]
    assert table.onset.iloc[0] == 3 and table.onset.isna().iloc[1]


def test_the_buttons_are_every_choice_once_by_category_in_the_taxonomys_order():
    rows = views.choice_rows()
    assert [c for c, _ in rows] == ["execution", "semantic", "unclear"]
    indices = [i for _, row in rows for i, _ in row]
    assert indices == sorted(indices) == list(range(len(CHOICES)))
    assert all(choice.category == c for c, row in rows for _, choice in row)


def test_the_summary_is_none_before_a_label_and_an_annotator_sees_their_own_quality(store):
    ann = Actor("ann", "annotator", False, "local")
    assert views.summary(store, ann) is None
    store.add_label(1, "ann", "execution", "slip")
    store.add_label(1, "bob", "semantic", "wrong_object")
    numbers = views.summary(store, ann)
    assert set(numbers.quality.annotator) == {"ann"}
    assert len(numbers.disagreements) == 1
    reviewer = views.summary(store, Actor("rev", "reviewer", False, "local"))
    assert set(reviewer.quality.annotator) == {"ann", "bob"}


def test_import_and_merge_reports_read_as_the_page_says_them():
    rep = SimpleNamespace(imported=["a.mp4", "b.mp4"], skipped=[("c.mp4", "not a video")])
    assert views.import_text(rep) == ("warning", "2 videos imported. Skipped:\n- `c.mp4`: "
                                                 "not a video")
    assert views.import_text(SimpleNamespace(imported=["a"], skipped=[])) == (
        "success", "1 videos imported.")
    assert views.upload_format("Labels.CSV") == "csv"
    assert views.upload_format("labels.json") == "json"
    merged = SimpleNamespace(episodes_added=1, episodes_matched=2, labels_added=3,
                             labels_skipped=4)
    assert views.merge_text(merged) == ("Episodes: 1 added, 2 matched. Labels: 3 added, 4 "
                                        "already present.")


def test_the_workspace_store_comes_first_in_the_store_list(tmp_path):
    assert views.store_urls(tmp_path) == [f"sqlite:///{tmp_path / 'results.db'}"]


def test_moving_the_slider_ticks_the_onset_and_unticking_declines_it():
    state = {"flash": ("success", "Saved ..."), "frame:2": 6}
    views.mark_onset(state, 2)
    assert state == {"frame:2": 6, "onset:2": True, "onset_declined:2": False}
    assert views.onset_of(state, 2) == 6
    stale = {**state, "onset:2": False}  # an untick from a browser never shown the tick
    views.onset_toggled(stale, 2)
    assert stale["onset:2"] is True and views.onset_of(stale, 2) == 6
    views.onset_drawn(state, 2)  # the page draws the box ticked
    state["onset:2"] = False  # and the person unticks it
    views.onset_toggled(state, 2)
    assert state["onset_declined:2"] is True and views.onset_of(state, 2) is None


def test_the_summarys_three_numbers_read_as_the_tab_shows_them(store):
    store.add_label(1, "ann", "execution", "slip")
    store.add_label(1, "bob", "semantic", "wrong_object")
    store.add_label(2, "ann", "execution", "slip")
    store.add_label(2, "bob", "execution", "slip")
    (annotators, kappa, why), suggestion, disagreements = views.summary(
        store, Actor("rev", "reviewer", False, "local")).metrics()
    assert annotators == "Annotators (Cohen's kappa)" and why == "2 episodes"
    assert kappa == "0.00"  # one agreement in two, and chance agreement one in two
    assert suggestion[0] == "Suggestion vs human (Cohen's kappa)" and suggestion[1] == "n/a"
    assert disagreements == ("Disagreements to adjudicate", 1, None)
