"""Suggestion rules on constructed traces whose failure type is known by construction."""

import numpy as np
import pytest

from tap_core.errors import AnalysisError
from tap_core.failures.suggest import SuggestConfig, suggest
from tap_core.store import LabelStore
from tap_core.taxonomy import validate
from tests.failure_fixtures import make_trace

EXPECTED = {
    "distractor_grasp": ("semantic", "wrong_object"),
    "closed_on_nothing": ("execution", "pre_grasp_misalignment"),
    "dropped": ("execution", "dropped_in_transport"),
    "freeze": ("semantic", "freezing"),
    "loop": ("semantic", "repetitive_looping"),
    "wrong_direction": ("semantic", "wrong_direction"),
    "ignored": ("semantic", "instruction_ignored"),
}


@pytest.mark.parametrize("kind", sorted(EXPECTED))
def test_rule_matches_constructed_failure(kind):
    s = suggest(make_trace(kind))
    assert (s.category, s.subtype) == EXPECTED[kind]
    validate(s.category, s.subtype)  # every suggestion is a taxonomy entry
    assert s.evidence


def test_distractor_grasp_evidence_names_object_and_time():
    s = suggest(make_trace("distractor_grasp"))
    assert "pepper" in s.evidence and "2.4 s" in s.evidence
    assert s.onset_frame == 12


def test_closed_on_nothing_evidence_gives_distance():
    s = suggest(make_trace("closed_on_nothing"))
    assert "within 0.9 cm of the carrot" in s.evidence and "closed on nothing" in s.evidence
    assert s.onset_frame == 10


def test_closing_high_above_target_is_depth_misjudgement():
    trace = make_trace("closed_on_nothing")
    trace.ee_pos[:, 2] += 0.02  # closes 2.5 cm above the carrot's centre (still "near")
    s = suggest(trace, SuggestConfig(near_m=0.02))
    assert (s.category, s.subtype) == ("execution", "depth_misjudgement")
    assert "+2.5 cm in height" in s.evidence


def test_one_finger_contact_is_poor_contact():
    trace = make_trace("closed_on_nothing")
    trace.finger_contacts["carrot"][11:, 0] = True  # left finger only
    assert suggest(trace).subtype == "poor_contact"


def test_instructed_direction_overrides_goal_object():
    left = suggest(make_trace("wrong_direction", "push the carrot to the left"))
    right = suggest(make_trace("wrong_direction", "push the carrot to the right"))
    assert right.subtype == "wrong_direction"  # moved +y (left) although told right
    assert left.subtype != "wrong_direction"


def test_to_dict_round_trips_fields():
    d = suggest(make_trace("freeze")).to_dict()
    assert set(d) == {"category", "subtype", "evidence", "onset_frame"}
    assert d["onset_frame"] == 6


def test_suggest_config_refuses_out_of_range_thresholds():
    with pytest.raises(AnalysisError, match="near_m"):
        SuggestConfig(near_m=0)
    with pytest.raises(AnalysisError, match="freeze_frac"):
        SuggestConfig(freeze_frac=1.5)


def test_no_rule_is_unclear():
    trace = make_trace("ignored")
    trace.ee_pos[:] = np.linspace(
        trace.object_pos["carrot"][0] + [0, 0, 0.05],
        trace.object_pos["carrot"][0] + [0, 0, 0.2],
        21,
    )
    s = suggest(trace)
    assert s.category == "unclear" and s.subtype is None


def test_store_accepts_a_suggestion_object(tmp_path):
    store = LabelStore(f"sqlite:///{tmp_path / 'r.db'}")
    s = suggest(make_trace("dropped"))
    ep = store.add_episode(task="carrot", success=False, suggestion=s)
    assert store.episode(ep)["suggestion"] == s.to_dict()
