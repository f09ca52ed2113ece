"""The attention page under AppTest: defaults to the workspace's stage1 / stage2 / bc
checkpoints, every control exercised once, a dictionary feature's map beside Grad-CAM, bad
input shown as a message, never a traceback."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from streamlit.testing.v1 import AppTest

from tap_core import checkpoint
from tap_core.data.episode import write_episode
from tap_core.model import TapConfig, TapPolicy, Vocabulary
from tap_core.policies.spec import PolicyRef
from tap_core.workspace import mark_seeded
from tests.attention.test_gradcam import INSTRUCTION, SMALL, make_episode
from tests.conftest import run_app

PAGE = str(Path(__file__).resolve().parents[2] / "pages" / "attention.py")
ROLES = [("stage1", "inverse_dynamics"), ("stage2", "behavior_cloning"), ("bc", "behavior_cloning")]


def seed_workspace(root: Path, checkpoints: bool = True) -> Path:
    """A workspace with small stage1 / stage2 / bc checkpoints and two segmented episodes."""
    root.mkdir(parents=True, exist_ok=True)
    mark_seeded(root)
    if checkpoints:
        for i, (name, stage) in enumerate(ROLES):
            torch.manual_seed(i)
            policy = TapPolicy(SMALL, Vocabulary(Vocabulary.split(INSTRUCTION)))
            policy.stage = stage
            checkpoint.save(policy, root / "checkpoints" / f"{name}_final")
    for seed in range(2):
        write_episode(root / "datasets" / "expert", make_episode(4, seed=seed), f"ep{seed}")
    return root


def run_page(monkeypatch, root: Path) -> AppTest:
    return run_app(monkeypatch, PAGE, root)


def instruction_box(at: AppTest):
    """The instruction input (its key depends on the frame's source)."""
    return next(t for t in at.text_input if t.label.startswith("Instruction"))


def no_errors(at: AppTest) -> None:
    assert not at.exception, [e.message for e in at.exception]
    assert not at.error, [e.value for e in at.error]


def test_page_defaults_to_the_fixture_checkpoints_and_shows_three_overlays(monkeypatch,
                                                                           tmp_path) -> None:
    at = run_page(monkeypatch, seed_workspace(tmp_path / "ws"))
    no_errors(at)
    assert at.selectbox(key="ckpt_stage1").value == "checkpoints/stage1_final.safetensors"
    assert at.selectbox(key="ckpt_stage2").value == "checkpoints/stage2_final.safetensors"
    assert at.selectbox(key="ckpt_bc").value == "checkpoints/bc_final.safetensors"
    assert len(at.get("image")) >= 5  # frame, three overlays, colour bar
    assert instruction_box(at).value == INSTRUCTION
    masses = at.dataframe[0].value
    assert list(masses.columns)[-1] == "chance (pixel share)"
    np.testing.assert_allclose(masses.sum().to_numpy(), 1.0, atol=1e-6)


def test_every_control_once(monkeypatch, tmp_path) -> None:
    at = run_page(monkeypatch, seed_workspace(tmp_path / "ws"))
    steps = [
        lambda: at.selectbox(key="ckpt_bc").set_value("(none)"),
        lambda: at.selectbox(key="ckpt_stage2").set_value("checkpoints/bc_final.safetensors"),
        lambda: at.selectbox(key="ckpt_stage1").set_value("checkpoints/stage1_final.safetensors"),
        lambda: at.selectbox(key="episode").set_value(at.selectbox(key="episode").options[1]),
        lambda: at.slider(key="frame").set_value(3),
        lambda: instruction_box(at).input("put the spoon on the towel"),
        lambda: at.selectbox(key="target").set_value("dim:2"),
        lambda: at.selectbox(key="method").set_value("integrated_gradients"),
        lambda: at.selectbox(key="method").set_value("gradcam"),
        lambda: at.selectbox(key="layer").set_value("feature_act"),
        lambda: at.number_input(key="smoothgrad").set_value(2),
        lambda: at.radio(key="norm").set_value("per_map"),
        lambda: at.radio(key="norm").set_value("shared"),
    ]
    for step in steps:
        step()
        at.run()
        no_errors(at)
    for key in ("agg_episodes", "agg_stride", "sanity_frames"):
        at.number_input(key=key).set_value(2)
    at.run()
    at.button(key="agg_run").click()
    at.run()
    no_errors(at)
    tables = [df.value for df in at.dataframe]
    pointing = next(i for i, t in enumerate(tables) if "rate" in t.columns)  # the pointing game
    agg = tables[pointing - 1]  # the aggregate's region masses, drawn just before it
    assert set(agg["category"]) >= {"gripper", "target"} and (agg["frames"] > 0).all()
    at.button(key="sanity_run").click()
    at.run()
    no_errors(at)
    assert any("randomised" in df.value.columns for df in at.dataframe)
    rows = lambda: next(m for m in at.multiselect  # noqa: E731
                        if m.label == "Rows: frames of this episode")
    at.slider(key="frame").set_value(3).run()  # the export's rows follow the frame on screen
    assert rows().value == [3]
    at.slider(key="frame").set_value(1).run()
    assert rows().value == [1]
    at.toggle(key="export_follow").set_value(False).run()  # ... until the person picks rows
    assert rows().value == [1]
    rows().set_value([0, 2]).run()
    at.slider(key="frame").set_value(3).run()
    assert rows().value == [0, 2]
    other = at.multiselect(key="export_episodes").options[0]
    at.multiselect(key="export_episodes").set_value([other])
    at.button(key="export_figure").click()
    at.run()
    no_errors(at)
    assert at.session_state["figure_files"][1]["pdf"].startswith(b"%PDF")
    import io

    from PIL import Image

    said = Image.open(io.BytesIO(at.session_state["figure_files"][1]["png"])).text
    assert "frames 0,2," in said["Description"]  # the rows, read back from the file itself
    at.button(key="export_video").click()
    at.run()
    at.button(key="export_rrd").click()
    at.run()
    no_errors(at)
    assert at.session_state["video_bytes"][1][4:8] == b"ftyp"
    assert at.session_state["rrd_bytes"][1].startswith(b"RRF2")


def test_live_sim_frame(monkeypatch, tmp_path) -> None:
    pytest.importorskip("mujoco")
    at = run_page(monkeypatch, seed_workspace(tmp_path / "ws"))
    at.radio(key="source").set_value("Live sim")
    at.run()
    no_errors(at)
    at.selectbox(key="live_scenario").set_value("distractors")
    at.number_input(key="live_seed").set_value(1)
    at.number_input(key="live_steps").set_value(1)
    at.selectbox(key="live_task").set_value(at.selectbox(key="live_task").options[1])
    at.run()
    no_errors(at)
    assert instruction_box(at).value  # the live scene's own instruction
    assert len(at.get("image")) >= 4
    at.multiselect(key="export_scenarios").set_value(["standard"])
    at.button(key="export_figure").click()
    at.run()
    no_errors(at)
    assert at.session_state["figure_files"][1]["svg"].count(b"<svg") == 1


def test_a_typed_column_title_names_the_column_in_maps_tables_and_the_figure(
        monkeypatch, tmp_path) -> None:
    at = run_page(monkeypatch, seed_workspace(tmp_path / "ws"))
    at.text_input(key="title_stage2").input("TAP ($5k steps)").run()
    no_errors(at)
    assert any(r"TAP (\$5k steps): " in c.value for c in at.caption)  # "Peak on: ..."
    assert any(r"TAP (\$5k steps)" in df.value.columns for df in at.dataframe)
    at.button(key="export_figure").click().run()  # a "$" in a title must not break the figure
    no_errors(at)
    assert at.session_state["figure_files"][1]["png"][1:4] == b"PNG"


def test_bad_input_is_a_message_not_a_traceback(monkeypatch, tmp_path) -> None:
    root = seed_workspace(tmp_path / "ws")
    other = TapPolicy(TapConfig(image_size=32, encoder_channels=(8, 8), feature_channels=8,
                                token_grid=4, d_model=16, n_heads=2))
    other.stage = "behavior_cloning"
    checkpoint.save(other, root / "checkpoints" / "other_config")
    at = run_page(monkeypatch, root)
    at.selectbox(key="ckpt_stage2").set_value("checkpoints/other_config.safetensors")
    at.run()
    assert not at.exception
    assert any("another config" in e.value for e in at.error)
    at.selectbox(key="ckpt_stage2").set_value("checkpoints/stage2_final.safetensors")
    instruction_box(at).input("   ")
    at.run()
    assert not at.exception and not at.error  # it asks for one: Stage 1 alone is shown
    assert any("No instruction: type one above" in i.value for i in at.info)


def test_without_fixture_checkpoints_the_page_says_so(monkeypatch, tmp_path) -> None:
    at = run_page(monkeypatch, seed_workspace(tmp_path / "ws", checkpoints=False))
    no_errors(at)
    assert any("No checkpoints" in i.value for i in at.info)
    root = tmp_path / "ws"
    torch.manual_seed(0)
    checkpoint.save(TapPolicy(SMALL), root / "runs" / "mine")
    at = run_page(monkeypatch, root)
    no_errors(at)
    assert any("pick any checkpoint" in i.value for i in at.info)
    assert at.selectbox(key="ckpt_stage1").value == "runs/mine.safetensors"


def test_page_on_the_committed_fixtures(monkeypatch, tmp_path) -> None:
    """A workspace seeded from fixtures/: the experiment's checkpoints and sample episodes."""
    fixtures = Path(__file__).resolve().parents[2] / "fixtures"
    if not (fixtures / "checkpoints" / "stage2.safetensors").is_file():
        pytest.skip("fixtures/checkpoints not produced yet")
    at = run_page(monkeypatch, tmp_path / "ws")  # not seeded yet: seeded from fixtures/
    assert not at.exception and not at.error, [e.value for e in at.error]
    picked = [s.value for s in at.selectbox][:3]
    assert [Path(str(p)).name.split(" ")[0] for p in picked] == [
        "stage1.safetensors", "stage2.safetensors", "bc.safetensors"]
    assert len(at.get("image")) >= 6  # region masses, frame, three overlays, colour bar
    assert any("Where each model looks" in m.value for m in at.markdown)
    claim = " ".join(c.value for c in at.caption)
    assert "Share ÷ chance: gripper Stage 1 (no text) ×" in claim
    assert "Over 2 episodes the intervals resample only those" in claim
    from tap_core.attention.regions import approach_frame
    from tap_core.data.episode import read_episode

    first = read_episode(Path(at.selectbox(key="episode").value))
    assert at.slider(key="frame").value == approach_frame(first.seg) > 0  # not frame 0
    at.slider(key="frame").set_value(3).run()
    assert not at.exception and not at.error


def test_defaults_are_stated_and_the_shared_scale_is_per_model(monkeypatch, tmp_path) -> None:
    """Per-map scaling, the translation target and the post-FiLM layer by default, each with
    its definition on the page; the shared option says what its scale means."""
    at = run_page(monkeypatch, seed_workspace(tmp_path / "ws"))
    no_errors(at)
    assert at.radio(key="norm").value == "per_map"
    assert at.selectbox(key="target").value == "translation_norm"
    assert at.selectbox(key="layer").value == "feature_act"
    captions = " ".join(c.value for c in at.caption)
    assert "translation_norm" in captions and "after FiLM" in captions
    assert "own maximum" in captions
    at.radio(key="norm").set_value("shared").run()
    no_errors(at)
    assert "99th percentile over the episode" in " ".join(c.value for c in at.caption)


def test_a_qwen_vla_folder_in_the_workspace_is_a_column_of_the_page(monkeypatch, tmp_path):
    from tap_core.policies.tiny import write_tiny_qwen

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    root = seed_workspace(tmp_path / "ws")
    write_tiny_qwen(root / "models" / "tap-tiny")
    at = run_page(monkeypatch, root)
    assert "models/tap-tiny [qwen_fast VLA]" in at.selectbox(key="ckpt_stage2").options
    at.selectbox(key="ckpt_stage2").set_value("models/tap-tiny").run()
    no_errors(at)
    assert len(at.get("image")) >= 5  # frame, three overlays (one of them the VLA's), colour bar


def test_a_policy_named_by_spec_is_a_column_with_sanity_checks(monkeypatch, tmp_path):
    from tap_core.policies.tiny import write_tiny_qwen

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.delenv("TAP_ALLOW_CODE", raising=False)
    root = seed_workspace(tmp_path / "ws")
    outside = write_tiny_qwen(tmp_path / "elsewhere" / "tap-tiny")
    folder = write_tiny_qwen(root / "own" / "tap-tiny").resolve()
    at = run_page(monkeypatch, root)
    for typed, why in (("nospec", "is missing from"), (f"qwen_fast:{outside}", "lies outside"),
                       (f"callable:os:system@touch {tmp_path / 'pwned'}", "TAP_ALLOW_CODE=1"),
                       ("qwen_fast:../elsewhere/tap-tiny", "lies outside")):
        at.text_input(key="own_policy_spec").set_value(typed).run()
        assert [e.value for e in at.error if why in e.value], (typed, at.error)
        assert not at.exception
    assert not (tmp_path / "pwned").exists()
    at.text_input(key="own_policy_spec").set_value("qwen_fast:own/tap-tiny").run()
    spec = f"qwen_fast:{folder}"
    assert f"{spec} [policy spec]" in at.selectbox(key="ckpt_bc").options
    at.selectbox(key="ckpt_bc").set_value(spec).run()
    no_errors(at)
    columns = [c for df in at.dataframe for c in df.value.columns]
    assert "tap-tiny (instruction)" in columns and "Standard BC (instruction)" not in columns
    at.number_input(key="sanity_frames").set_value(1).run()
    at.button(key="sanity_run").click().run()
    no_errors(at)
    tables = [df.value for df in at.dataframe]
    assert any("randomised" in t.columns and "lm_head" in set(t["randomised"]) for t in tables)


def test_the_instruction_swap_shows_each_instructed_model_under_both_texts(monkeypatch,
                                                                          tmp_path) -> None:
    """Stage 2 and BC get two maps of one frame, under the episode's instruction and another;
    Stage 1, which reads no instruction, gets none; how far attention moved is a number."""
    at = run_page(monkeypatch, seed_workspace(tmp_path / "ws"))
    no_errors(at)
    images = len(at.get("image"))
    at.toggle(key="swap_on").set_value(True).run()
    no_errors(at)
    moved = [m.value for m in at.markdown if "attention moved" in m.value]
    assert len(moved) == 2  # stage2 and bc, not stage1
    assert all(0.0 <= float(m.split("attention moved: ")[1].split(" ")[0]) <= 1.0 for m in moved)
    assert len(at.get("image")) == images + 4  # two maps each of Stage 2 and BC
    at.selectbox(key="swap_text").set_value("(type one)").run()
    at.text_input(key="swap_custom").input("lift the green block").run()
    no_errors(at)
    assert any(m.value == "**lift the green block**" for m in at.markdown)


def test_representation_probes_run_on_the_workspaces_episodes_and_offer_the_csv(
        monkeypatch, tmp_path) -> None:
    """Also: the section opens on each Stage 1's own objective, as its sidecar states it
    (measured here by `tap evaluate-stage1`'s functions on the workspace's episodes)."""
    from tap_core.evaluation import inverse_dynamics as idm
    from tap_core.inventory import ID_COLUMN, inverse_dynamics_text

    root = seed_workspace(tmp_path / "ws")
    stage1 = root / "checkpoints" / "stage1_final.safetensors"
    at = run_page(monkeypatch, root)
    assert any("5 or more instructed episodes" in i.value and "it has 2" in i.value
               for i in at.info)  # two demos: what probes need, not numbers
    for seed in range(2, 5):
        write_episode(root / "datasets" / "expert", make_episode(4, seed=seed), f"ep{seed}")
    at = run_page(monkeypatch, root)
    quality = next(df.value for df in at.dataframe if ID_COLUMN in df.value.columns)
    assert list(quality["model"]) == ["Stage 1 (no text)"]  # Stage 2 and BC have no such
    assert list(quality[ID_COLUMN]) == ["not measured"]
    assert any("tap evaluate-stage1" in c.value for c in at.caption)
    policy = checkpoint.load(stage1)
    episodes, _ = idm.load_episodes(root / "datasets" / "expert", None,
                                    image_size=policy.cfg.image_size,
                                    control_hz=idm.policy_control_hz(policy))
    checkpoint.update_sidecar(stage1, idm.SIDECAR_KEY, idm.sidecar_summary(
        idm.evaluate(policy, episodes, n_boot=10, progress=False)))
    at.run()
    quality = next(df.value for df in at.dataframe if ID_COLUMN in df.value.columns)
    assert list(quality[ID_COLUMN]) == [inverse_dynamics_text(checkpoint.read_sidecar(stage1))]
    assert quality[ID_COLUMN].iloc[0].count("/") == 4  # dx/dy/dz (oracle's dx/dy/dz)
    at.button(key="probe_run").click().run()
    no_errors(at)
    table = next(df.value for df in at.dataframe if "ee_pos" in df.value.index)
    assert set(table.columns) == {"Standard BC (instruction)", "Stage 1 (no text)",
                                  "Stage 2 (instruction)"}
    read = table.loc[["action", "ee_pos", "gripper_opening"]]  # the tiny scenes show no target
    assert read.notna().all().all() and (read <= 1).all().all()
    cka = next(df.value for df in at.dataframe if "within_task_cka" in df.value.columns)
    assert len(cka) == 3  # every pair of the three models
    assert any(b.label == "probes.csv" for b in at.get("download_button"))
    weights = next(df.value for df in at.dataframe if "reference" in df.value.columns)
    pairs = weights.set_index(["model", "reference"])
    assert len(pairs.xs("Stage 2 (instruction)", level="model")) >= 2  # the other two models
    # Stage 2 starts from Stage 1: its phi moved from Stage 1's less than from BC's
    s2 = pairs.loc["Stage 2 (instruction)"]
    assert s2.loc["Stage 1 (no text)", "phi"] < s2.loc["Standard BC (instruction)", "phi"]


def test_specs_that_pass_the_typing_check_and_fail_to_load_are_named_errors(monkeypatch,
                                                                            tmp_path):
    """Security pass 2, rows 10-11: each typed spec below parses, then fails when the page
    loads it (a device that is not there, a repeated or smuggled option, options the kind
    refuses, a path no file system holds). Each is one named error, no traceback, no path
    outside the workspace, and the page goes on drawing the other columns."""
    from tap_core.policies.tiny import write_tiny_qwen

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    root = seed_workspace(tmp_path / "ws")
    write_tiny_qwen(root / "models" / "tap-tiny")
    at = run_page(monkeypatch, root)
    native = "tap:checkpoints/stage2_final.safetensors"
    # a smuggled option stays the value it was typed in: a policy named "a&device=meta"
    smuggled = PolicyRef.untrusted(f"{native}?name=a%26device%3Dmeta", [root])
    assert smuggled.options == {"name": "a&device=meta"} and PolicyRef.parse(str(smuggled)) \
        == smuggled
    for typed in (f"{native}?device=cuda:99", f"{native}?x=1&x=2",
                  "qwen_fast:models/tap-tiny?dtype=float64",
                  "qwen_fast:models/tap-tiny?unnorm_key=nope", "qwen_fast:models/tap-tiny?size=0",
                  "qwen_fast:models/tap-tiny?size=-28", "expert", "tap:a\x00b", "tap:" + "x" * 300):
        at.text_input(key="own_policy_spec").set_value(typed).run()
        assert not at.exception, (typed, [e.message for e in at.exception])
        options = [o for o in at.selectbox(key="ckpt_stage2").options if "[policy spec]" in o]
        if options:  # typed in: pick it, and the load fails by name
            at.selectbox(key="ckpt_stage2").set_value(options[0].rsplit(" [", 1)[0]).run()
            assert not at.exception, (typed, [e.message for e in at.exception])
        assert len(at.error) >= 1, typed
        shown = " ".join(e.value for e in at.error)
        assert "Traceback" not in shown and str(tmp_path) not in shown, (typed, shown)
        at.selectbox(key="ckpt_stage2").set_value("checkpoints/stage2_final.safetensors").run()


def test_a_dictionary_features_map_beside_gradcam(monkeypatch, tmp_path) -> None:
    """On a workspace seeded from fixtures/ (checkpoints, episodes, fixtures/features): the
    picked spatial feature's map is views.features.feature_map of the frame shown, drawn at the
    frame's size beside the three Grad-CAM maps; a layer that is not spatial shows the
    feature's activation; the exported grid gets the feature's column."""
    import io

    from PIL import Image

    from tap_core.data.episode import read_episode
    from tap_core.features.report import dictionary
    from tap_core.views import features as fviews

    fixtures = Path(__file__).resolve().parents[2] / "fixtures"
    if not (fixtures / "features" / "reconstruction.csv").is_file():
        pytest.skip("fixtures/features not produced yet")
    at = run_page(monkeypatch, tmp_path / "ws")  # seeded from fixtures/
    no_errors(at)
    images = len(at.get("image"))
    at.toggle(key="feat_on").set_value(True).run()
    no_errors(at)
    assert at.selectbox(key="feat_model").value == "tap_stage2"
    assert at.selectbox(key="feat_layer:tap_stage2").value == "phi_map"
    at.slider(key="frame").set_value(3).run()
    no_errors(at)
    pick, source, frame, shown = at.session_state["feature_shown"]
    folder, model, layer, feature = pick
    assert (model, layer, frame) == ("tap_stage2", "phi_map", 3)
    assert len(at.get("image")) == images + 1  # one more map in the frame's row
    ep = read_episode(Path(source[1]))
    text = instruction_box(at).value
    policy = checkpoint.load(fixtures / "checkpoints" / "stage2.safetensors").eval()
    sae, _ = dictionary(folder, model, layer)
    want = fviews.feature_map(policy, sae, fviews.Frames(np.asarray(ep.frames), text), frame,
                              layer, feature)
    assert shown.shape == ep.frames.shape[1:3]  # the frame's size, as the Grad-CAM maps
    np.testing.assert_allclose(shown, want, rtol=1e-5, atol=1e-6)
    label = fviews.feature_label(fviews.feature_table(folder, model, layer), feature)
    captions = [i.caption for e in at.get("image") for i in e.proto.imgs]
    assert any(label in c for c in captions)
    at.radio(key="norm").set_value("shared").run()  # its p99 over the episode, as Grad-CAM's
    no_errors(at)
    shared = at.session_state["feature_shown"][3]
    assert shared.max() <= 1.0 and not np.allclose(shared, want)
    at.button(key="export_figure").click().run()
    no_errors(at)
    said = Image.open(io.BytesIO(at.session_state["figure_files"][1]["png"])).text
    assert f"feature tap_stage2 · phi_map #{feature}" in " ".join(said.values())
    at.selectbox(key="feat_layer:tap_stage2").set_value("readout").run()
    no_errors(at)
    readout = int(at.selectbox(key="feat_feature:tap_stage2:readout").value)
    got = fviews.feature_on_frame(folder, model, "readout", readout, np.asarray(ep.frames),
                                  frame, text)
    (metric,) = [m for m in at.metric if m.label == f"tap_stage2 · readout #{readout}"]
    assert got.map is None and metric.value == f"{got.activation:.3g}"
    assert any("not spatial" in c.value for c in at.caption)
    # a Stage 2 dictionary without an instruction: a named error beside the Stage 1 map
    instruction_box(at).set_value("").run()
    assert not at.exception
    assert [e.value for e in at.error] == [
        f"tap_stage2 / readout #{readout}: tap_stage2 reads an instruction: type one to read "
        "its features"]


def test_the_feature_picker_without_dictionaries_is_a_named_error(monkeypatch, tmp_path):
    at = run_page(monkeypatch, seed_workspace(tmp_path / "ws"))
    at.toggle(key="feat_on").set_value(True).run()
    assert not at.exception
    assert any("no dictionaries here" in e.value and "tap features train" in e.value
               for e in at.error)
