"""tap_core.views.perturbation: the Perturbation page's controls to a Perturbation and back,
its sweep, and its words."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from tap_core.errors import TapError
from tap_core.evaluation.protocol import PAPER_SCENARIOS
from tap_core.experiment import EXPORTED_COMPARISONS
from tap_core.sim import SCENARIOS, Perturbation
from tap_core.views import perturbation as views
from tap_core.workspace import FIXTURES


def test_colours_convert_between_the_picker_and_rgb():
    assert views.hex_colour((1.0, 0.5, 0.0)) == "#ff8000"
    assert views.rgb_colour("#ff8000") == (1.0, 128 / 255, 0.0)
    assert views.rgb_colour(views.hex_colour((0.2, 0.4, 0.6))) == (51 / 255, 102 / 255,
                                                                   153 / 255)


def test_the_controls_of_a_perturbation_describe_it_again():
    p = Perturbation(camera_azimuth=12.0, tablecloth=None, distractor_count=2,
                     light_direction=(0.5, 0.0, -1.0), light_color=(1.0, 0.2, 0.6),
                     instruction=1)
    state = views.control_values(p)
    assert state["pt_camera_azimuth"] == 12.0 and state["pt_tablecloth"] == views.WOOD
    assert state["pt_light_color"] == "#ff3399" and state["pt_light_x"] == 0.5
    assert state["pt_instruction"] == 1 and state["pt_instruction_text"] == ""
    assert views.perturbation_of(state, state["pt_instruction"], None) == p


def test_a_custom_instruction_is_kept_and_an_empty_one_refused():
    state = views.control_values(Perturbation())
    p = views.perturbation_of(state, views.CUSTOM_TEXT, "put the spoon in the bowl")
    assert p.instruction == "put the spoon in the bowl"
    with pytest.raises(TapError, match="custom instruction is empty"):
        views.perturbation_of(state, views.CUSTOM_TEXT, "")


def test_named_distractors_override_the_count():
    state = {**views.control_values(Perturbation()), "pt_distractors": ["red_cube"],
             "pt_distractor_count": 3}
    p = views.perturbation_of(state, 0, None)
    assert p.distractors == ("red_cube",) and p.distractor_count == 0


def test_an_edit_away_from_the_preset_is_named_and_its_values_are_not():
    name = "standard"
    state = {"pt_preset": name, "pt_variant": 5,
             **views.control_values(SCENARIOS[name].variant(0))}
    assert views.preset_variant(state) == (name, 0)  # the variant clipped to the preset's
    assert views.edited_from_preset(state) is None
    state["pt_camera_azimuth"] += 5
    assert views.edited_from_preset(state) == name
    assert views.edited_from_preset({"pt_preset": "no such preset"}) is None


def test_a_grid_sweep_runs_on_the_scene_shown_and_the_protocol_on_the_papers():
    models = {"bc": str(FIXTURES / "checkpoints" / "bc.safetensors")}
    scene = Perturbation(light_intensity=0.5)
    grid = views.sweep_config(views.GRID, "camera.azimuth=-30:30:10", "put_carrot_on_plate",
                              models, 3, 2, scene, "sqlite:///x.db")
    assert grid.scenarios == [f"camera.azimuth={a}" for a in range(-30, 31, 10)]
    assert grid.trials == 3 and grid.workers == 2 and grid.store_url == "sqlite:///x.db"
    assert grid.overrides["camera.azimuth=-30"] == {"camera_azimuth": -30.0,
                                                    "light_intensity": 0.5}
    assert all(o["light_intensity"] == 0.5 for o in grid.overrides.values())
    protocol = views.sweep_config("Five-scenario protocol", "ignored", "put_carrot_on_plate",
                                  models, 1, 1, scene, "sqlite:///x.db")
    assert protocol.scenarios == list(PAPER_SCENARIOS)


def test_the_stored_azimuth_curve_is_where_the_experiment_exports_it(tmp_path):
    assert views.AZIMUTH_CURVE == EXPORTED_COMPARISONS["azimuth_curve.csv"]
    assert views.azimuth_curve(FIXTURES) == FIXTURES / "comparisons" / "azimuth_curve.csv"
    assert views.azimuth_curve(tmp_path) is None


def test_a_runs_outcome_and_a_sweeps_progress_read_as_the_page_says_them():
    ok = SimpleNamespace(rollout=SimpleNamespace(partial=True, success=True, actions=[0] * 12),
                         row={}, episode_id=4)
    assert views.outcome_text(ok) == ("partial: yes · entire: yes · 12 steps",
                                      "Stored as episode #4.")
    failed = SimpleNamespace(rollout=SimpleNamespace(partial=False, success=False,
                                                     actions=[0] * 3),
                             row={"suggestion": {"category": "execution"}}, episode_id=5)
    assert views.outcome_text(failed)[1] == (
        "Stored as episode #5: in the failure-labelling queue (suggested: execution / ?).")
    running = SimpleNamespace(done=2, total=8, running=True, cancelled=False)
    assert views.sweep_progress(running) == (0.25, "2/8 trials · running")
    stopped = SimpleNamespace(done=3, total=8, running=False, cancelled=True)
    assert views.sweep_progress(stopped) == (0.375, "3/8 trials · cancelled (Run sweep "
                                             "resumes; finished trials are not run again)")
    empty = SimpleNamespace(done=0, total=0, running=False, cancelled=False)
    assert views.sweep_progress(empty) == (1.0, "0/0 trials · finished")
