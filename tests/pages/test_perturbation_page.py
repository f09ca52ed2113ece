"""The perturbation page under AppTest: presets fill the controls, bad values are messages,
Run stores two paired rollouts (failures reach the labelling queue), a dictionary feature is
steered beside the unsteered run from the scene shown, sweeps resume."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
from streamlit.testing.v1 import AppTest

from tap_core.sim import SCENARIOS
from tap_core.store import LabelStore
from tap_core.views import features as fviews
from tap_core.workspace import FIXTURES, mark_seeded
from tests.conftest import run_app
from tests.evaluation.test_robustness import tiny_checkpoint

PAGE = str(Path(__file__).resolve().parents[2] / "pages" / "perturbation.py")
TASK = "push_pumpkin_left"


def workspace(root: Path, checkpoints: bool) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    mark_seeded(root)
    if checkpoints:
        tiny_checkpoint(root / "checkpoints" / "stage2", seed=1)
        tiny_checkpoint(root / "checkpoints" / "bc", seed=2)
    return root


def run_page(monkeypatch, root: Path) -> AppTest:
    at = run_app(monkeypatch, PAGE, root)
    at.selectbox(key="pt_task").set_value(TASK).run()
    return at


def errors(at: AppTest) -> list[str]:
    assert not at.exception, [e.message for e in at.exception]
    return [e.value for e in at.error]


def test_presets_fill_the_controls_and_bad_values_are_messages(monkeypatch, tmp_path) -> None:
    at = run_page(monkeypatch, workspace(tmp_path / "ws", checkpoints=False))
    assert errors(at) == []
    assert any("falling back to the scripted expert" in i.value for i in at.info)
    assert len(at.get("image")) == 2  # the 128x128 observation and the larger preview
    at.selectbox(key="pt_preset").set_value("viewpoint").run()
    at.number_input(key="pt_variant").set_value(2).run()
    want = SCENARIOS["viewpoint"].variant(2)
    assert at.slider(key="pt_camera_elevation").value == want.camera_elevation
    assert at.slider(key="pt_camera_distance").value == want.camera_distance
    assert "camera at" in at.caption[1].value
    at.selectbox(key="pt_preset").set_value("distractors").run()
    shown, variant = at.caption[1].value, at.number_input(key="pt_variant").value
    assert variant == 2  # the variant index carries over to the new preset
    assert all(name in shown for name in SCENARIOS["distractors"].variant(2).distractors)
    assert not any(c.value.startswith("Edited") for c in at.caption)  # the preset as loaded
    # distractors by name or by count: the count is off while names are picked, and at most
    # five names are offered
    assert at.slider(key="pt_distractor_count").proto.disabled
    assert at.multiselect(key="pt_distractors").proto.max_selections == 5
    at.multiselect(key="pt_distractors").set_value([]).run()
    assert errors(at) == [] and not at.slider(key="pt_distractor_count").proto.disabled
    assert any("Edited: the controls no longer show the preset distractors (variant 2)"
               in c.value for c in at.caption)
    # bad values: a message naming the problem, no traceback
    at.slider(key="pt_camera_elevation").set_value(-60.0).run()  # reruns the fragment only
    assert any("inside or below the table" in e for e in errors(at))
    at.slider(key="pt_camera_elevation").set_value(0.0).run()
    at.selectbox(key="pt_instruction").set_value("custom text...").run()
    assert any("custom instruction is empty" in e for e in errors(at))
    at.text_input(key="pt_instruction_text").input("shove the pumpkin left").run()
    assert errors(at) == [] and "shove the pumpkin left" in at.caption[1].value
    at.text_input(key="pt_sweep_spec").set_value("camera.azimuth=0:10:0").run()
    assert any("step must not be 0" in e for e in errors(at))
    at.slider(key="pt_camera_elevation").set_value(-60.0).run()
    at.button(key="pt_run").click().run()
    assert any("fix the perturbation" in e for e in errors(at))
    assert "pt_runs" not in at.session_state


def test_run_pairs_two_policies_and_stores_failures(monkeypatch, tmp_path) -> None:
    root = workspace(tmp_path / "ws", checkpoints=True)
    at = run_page(monkeypatch, root)
    assert errors(at) == [] and not any("No fixtures'" in i.value for i in at.info)
    assert at.selectbox(key="pt_policy_a").value == "checkpoints/stage2.safetensors"
    assert at.selectbox(key="pt_policy_b").value == "checkpoints/bc.safetensors"
    at.slider(key="pt_camera_azimuth").set_value(10.0).run()
    at.button(key="pt_run").click().run()
    assert errors(at) == []
    _, runs = at.session_state["pt_runs"]
    assert [r.name for r in runs] == ["stage2", "bc"]
    np.testing.assert_array_equal(runs[0].rollout.frames[0], runs[1].rollout.frames[0])
    assert all(r.maps is not None for r in runs)
    assert at.slider(key="pt_cam_frame").max == len(runs[0].rollout.actions) - 1
    at.slider(key="pt_cam_frame").set_value(5).run()
    assert errors(at) == []
    store = LabelStore(f"sqlite:///{root / 'results.db'}")
    failed = {e["model"] for e in store.episodes(failures_only=True)}
    store.close()
    assert failed == {r.name for r in runs if not r.rollout.success} and failed
    assert any("failure-labelling queue" in c.value for c in at.caption)
    # both runs are shown as replays at 384 px from both cameras, and the 3D .rrd is offered
    assert not at.warning, [w.value for w in at.warning]
    for run in runs:
        shown = at.session_state[f"pt_replay_{run.episode_id}:shown"]
        assert set(shown) == {"third_person", "closeup"}
        assert all(Path(p).is_file() and "-384-" in Path(p).name for p in shown.values())
    assert any("rerun replay-" in c.value for c in at.caption)


def test_sweep_runs_in_the_background_and_resumes(monkeypatch, tmp_path) -> None:
    at = run_page(monkeypatch, workspace(tmp_path / "ws", checkpoints=False))
    at.text_input(key="pt_sweep_spec").set_value("camera.azimuth=-10,10").run()
    at.number_input(key="pt_sweep_trials").set_value(1).run()
    at.number_input(key="pt_sweep_workers").set_value(1).run()
    at.button(key="pt_sweep_run").click().run()
    task = at.session_state["pt_sweep"]
    assert task.wait(90) and task.error is None and task.done == task.total == 2
    at.run()
    assert errors(at) == []
    assert any("2 of 2 trials" in c.value for c in at.caption)
    table = at.dataframe[0].value
    assert list(table["strength"]) == [-10.0, 10.0] and set(table["trials"]) == {1}
    at.button(key="pt_sweep_run").click().run()  # resume: everything is stored already
    again = at.session_state["pt_sweep"]
    assert again.wait(30) and again.result is not None and len(again.result) == 2
    at.radio(key="pt_sweep_mode").set_value("Five-scenario protocol").run()
    assert errors(at) == [] and any("No trials of this sweep" in c.value for c in at.caption)


def test_a_users_own_policy_module_runs_beside_a_checkpoint(monkeypatch, tmp_path) -> None:
    """Policy B named by spec (a module of the user's): it runs from the same initial state, has
    no Grad-CAM (it names no layer), its failure is stored and replayed like any other."""
    root = workspace(tmp_path / "ws", checkpoints=True)
    monkeypatch.delenv("TAP_ALLOW_CODE", raising=False)
    at = run_page(monkeypatch, root)
    at.selectbox(key="pt_policy_b").set_value("your own policy (a KIND:PATH spec)...").run()
    at.text_input(key="pt_spec_b").set_value(f"callable:os:system@touch {tmp_path / 'pwned'}")
    at.run()
    at.button(key="pt_run").click().run()
    assert any("TAP_ALLOW_CODE=1" in e for e in errors(at)) and not at.exception
    assert not (tmp_path / "pwned").exists()  # refused: a typed spec runs no code by default
    monkeypatch.setenv("TAP_ALLOW_CODE", "1")  # the server's starter opts in
    at.text_input(key="pt_spec_b").set_value("callable:nope_pkg:load").run()
    at.button(key="pt_run").click().run()
    assert any("nope_pkg" in e for e in errors(at))
    at.text_input(key="pt_spec_b").set_value(
        "callable:tests.evaluation.user_policy:load@0.01").run()
    at.button(key="pt_run").click().run()
    assert errors(at) == []
    _, runs = at.session_state["pt_runs"]
    assert [r.name for r in runs] == ["stage2", "load"]
    assert runs[1].maps is None and np.all(runs[1].rollout.actions[:, 0] == np.float32(0.01))
    shown = at.session_state[f"pt_replay_{runs[1].episode_id}:shown"]
    assert all(Path(p).is_file() and "-384-" in Path(p).name for p in shown.values())


def test_the_experiments_stored_azimuth_curve_is_shown(monkeypatch, tmp_path) -> None:
    import pandas as pd

    from tap_core.evaluation.tables import robustness_curve

    root = workspace(tmp_path / "ws", checkpoints=False)
    at = run_page(monkeypatch, root)
    assert not [e for e in at.expander if "camera-azimuth curve" in e.label]
    rows = pd.DataFrame([{"scenario": f"camera.azimuth={a}", "task": TASK, "model": m,
                          "success": t < k, "split": "test"}
                         for a, k in ((-10, 1), (0, 4), (10, 2)) for m in ("a", "b")
                         for t in range(4)])
    (root / "comparisons").mkdir()
    robustness_curve(rows).to_csv(root / "comparisons" / "azimuth_curve.csv", index=False)
    at = run_page(monkeypatch, root)
    assert errors(at) == []
    (box,) = [e for e in at.expander if "camera-azimuth curve" in e.label]
    assert "24 trials, 4 per point" in box.caption[0].value and len(box.get("image")) == 1
    (root / "comparisons" / "azimuth_curve.csv").write_text("dimension,rate\nx,500\n")
    at = run_page(monkeypatch, root)
    assert any("missing column(s)" in e for e in errors(at))


def test_the_instruction_swap_runs_policy_a_from_one_state_under_two_instructions(
        monkeypatch, tmp_path) -> None:
    root = workspace(tmp_path / "ws", checkpoints=True)
    at = run_page(monkeypatch, root)
    # the grounding scenario's table: both objects are there, only the instruction differs
    at.selectbox(key="pt_task").set_value("shared_put_carrot_on_plate").run()
    at.toggle(key="pt_swap").set_value(True).run()
    at.selectbox(key="pt_swap_text").set_value("custom text...").run()
    at.button(key="pt_run").click().run()
    assert any("needs the other instruction" in e for e in errors(at))  # nothing typed yet
    at.text_input(key="pt_swap_custom").input("put the spoon on the towel").run()
    at.button(key="pt_run").click().run()
    assert errors(at) == []
    _, runs = at.session_state["pt_runs"]
    assert [r.name for r in runs] == ["stage2 · put the carrot on the plate",
                                      "stage2 · put the spoon on the towel"]
    assert [r.instruction for r in runs] == ["put the carrot on the plate",
                                             "put the spoon on the towel"]
    np.testing.assert_array_equal(runs[0].rollout.frames[0], runs[1].rollout.frames[0])
    store = LabelStore(f"sqlite:///{root / 'results.db'}")
    stored = {store.episode(r.episode_id)["model"] for r in runs}
    store.close()
    assert stored == {"stage2"} and runs[0].episode_id != runs[1].episode_id


# ----------------------------------------------------------------------------- steering
STEER_TASK = "lift_block"  # 40 steps: the shortest episodes


def with_dictionaries(root: Path) -> Path:
    """A workspace holding the fixtures' Stage 2, BC and Stage 1 checkpoints and their
    dictionaries (fixtures/features), nothing else."""
    workspace(root, checkpoints=False)
    (root / "checkpoints").mkdir()
    for name in ("stage2", "bc", "stage1"):
        for ext in (".safetensors", ".json"):
            shutil.copy(FIXTURES / "checkpoints" / f"{name}{ext}", root / "checkpoints")
    shutil.copytree(FIXTURES / "features", root / "features",
                    ignore=shutil.ignore_patterns("top_frames*"))
    return root


def test_a_feature_steered_beside_unsteered_from_the_scene_shown(monkeypatch, tmp_path) -> None:
    root = with_dictionaries(tmp_path / "ws")
    at = run_app(monkeypatch, PAGE, root)
    at.selectbox(key="pt_task").set_value(STEER_TASK).run()
    at.slider(key="pt_camera_azimuth").set_value(10.0).run()
    assert errors(at) == []
    assert at.selectbox(key="pt_steer_policy").value == "stage2"  # Policy A
    assert any("the dictionaries of tap_stage2" in c.value for c in at.caption)
    assert at.selectbox(key="pt_steer_layer:tap_stage2").options == [
        "phi_map", "phi_pooled", "readout"]  # the kept dictionaries the folder holds
    at.selectbox(key="pt_steer_layer:tap_stage2").set_value("readout").run()
    at.selectbox(key="pt_steer_feature:tap_stage2:readout").set_value(200).run()
    at.number_input(key="pt_steer_alpha").set_value(4.0).run()
    at.button(key="pt_steer_run").click().run()
    assert errors(at) == []
    _, run = at.session_state["pt_steered"]
    pert = at.session_state["pt_perturbation"]
    assert pert.camera_azimuth == 10.0 and run.seed == at.number_input(key="pt_seed").value
    assert run.intervention == "readout#200 +4"
    np.testing.assert_array_equal(run.first_frames[0], run.first_frames[1])  # one state
    width = run.frames.shape[2] // 2
    assert not np.array_equal(run.frames[:, :, :width], run.frames[:, :, width:])  # it steered
    shown = next(d.value for d in at.dataframe if "delta" in d.value.columns)
    want = fviews.steered_side_by_side(root / "features", "tap_stage2", "readout", 200,
                                       STEER_TASK, run.seed, 4.0, False, pert)
    np.testing.assert_array_equal(want.first_frames[0], run.first_frames[0])
    pd.testing.assert_frame_equal(shown.reset_index(drop=True), want.delta)
    assert len(at.get("video")) == 1 and any(
        "both from seed" in c.value for c in at.caption)
    # another setting: the run shown says it is from earlier settings
    at.toggle(key="pt_steer_ablate").set_value(True).run()
    assert any("from earlier settings" in c.value for c in at.caption)


def test_steering_names_why_a_policy_cannot_be_steered(monkeypatch, tmp_path) -> None:
    root = with_dictionaries(tmp_path / "ws")
    tiny_checkpoint(root / "checkpoints" / "tiny", seed=3)
    monkeypatch.setenv("TAP_ALLOW_CODE", "1")
    at = run_page(monkeypatch, root)

    def steer_b() -> list[str]:
        at.selectbox(key="pt_steer_policy").set_value(
            at.selectbox(key="pt_steer_policy").options[1]).run()
        assert errors(at) == []
        return [i.value for i in at.info if i.value.startswith("No steering")]

    at.selectbox(key="pt_policy_b").set_value("scripted expert (reference)").run()
    (note,) = steer_b()
    assert "scripted expert has no network" in note and "\n" not in note
    at.selectbox(key="pt_policy_b").set_value("your own policy (a KIND:PATH spec)...").run()
    at.text_input(key="pt_spec_b").set_value("callable:tests.evaluation.user_policy:load@0.01")
    at.run()
    (note,) = steer_b()
    assert "a callable policy is not a native TAP policy" in note and "\n" not in note
    at.selectbox(key="pt_policy_b").set_value("checkpoints/tiny.safetensors").run()
    (note,) = steer_b()
    assert "no dictionary" in note and "tiny.safetensors" in note
    # Stage 1 has dictionaries, but acts towards a goal frame: a named error, no traceback
    at.selectbox(key="pt_policy_b").set_value("your own policy (a KIND:PATH spec)...").run()
    at.text_input(key="pt_spec_b").set_value("tap:checkpoints/stage1.safetensors").run()
    assert steer_b() == [] and any("the dictionaries of tap_stage1" in c.value
                                   for c in at.caption)
    at.button(key="pt_steer_run").click().run()
    assert any("is a Stage 1 policy" in e for e in errors(at))
    assert "pt_steered" not in at.session_state
    at.slider(key="pt_camera_elevation").set_value(-60.0).run()
    at.button(key="pt_steer_run").click().run()
    assert any("fix the perturbation above" in e for e in errors(at))
