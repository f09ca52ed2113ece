"""tap_core.views.attention: the Attention page's columns, episodes, opening frame, tables
and captions, computed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tap_core.attention import probes
from tap_core.attention.gradcam import AttentionConfig
from tap_core.checkpoint import CheckpointEntry
from tap_core.data.episode import Episode, write_episode
from tap_core.sim import CATEGORIES, TASKS
from tap_core.sim.env import CAT
from tap_core.views import attention as views

GRIPPER, TARGET, TABLE = (CATEGORIES.index(c) for c in ("gripper", "target", "table"))


def approaching(steps: int = 10, size: int = 16, seg: bool = True, instruction: str = "go"
                ) -> Episode:
    """A gripper pixel that walks to a target pixel, one column a frame."""
    segs = np.full((steps + 1, size, size), TABLE, np.uint8)
    for t in range(steps + 1):
        segs[t, 8, 10] = TARGET
        segs[t, 8, t] = GRIPPER
    return Episode(frames=np.zeros((steps + 1, size, size, 3), np.uint8),
                   actions=np.zeros((steps, 7), np.float32),
                   states=np.zeros((steps + 1, 4), np.float32), seg=segs if seg else None,
                   instruction=instruction, task="t" if instruction else "", source="expert")


def test_the_page_opens_where_the_gripper_has_closed_half_its_distance():
    # distance 10 at frame 0, closest 0 (frame 10): halfway (<= 5) first at frame 5
    assert views.opening_frame(approaching()) == 5
    assert views.opening_frame(approaching(seg=False)) == 0
    assert views.opening_frame(approaching(steps=1)) == 0  # at most the second-last frame


def test_measurable_episodes_need_segmentation_and_an_instruction_for_stage2(tmp_path):
    root = tmp_path / "data"
    write_episode(root, approaching(), name="a-demo")
    write_episode(root, approaching(seg=False), name="b-noseg")
    write_episode(root, approaching(instruction=""), name="c-play")
    names = lambda roles: [p.name for p in views.measurable_episodes(root, roles)]  # noqa: E731
    assert names(["stage1"]) == ["a-demo", "c-play"]
    assert names(["stage1", "stage2"]) == ["a-demo"]
    assert views.measurable_episodes(tmp_path / "missing", ["stage1"]) == []
    # instructed episodes first, then the rest, each in name order
    assert [p.name for p in views.source_episodes(root)] == ["a-demo", "b-noseg", "c-play"]


def test_the_frame_table_and_the_peaks_follow_the_maps():
    seg = np.full((4, 4), TABLE, np.uint8)
    seg[0, 0], seg[3, 3] = GRIPPER, TARGET
    on_gripper = np.zeros((4, 4), np.float32)
    on_gripper[0, 0] = 1.0
    on_target = np.zeros((4, 4), np.float32)
    on_target[3, 3], on_target[0, 0] = 3.0, 1.0
    maps = {"Stage 1": on_gripper, "Stage 2": on_target}
    table = views.mass_table(maps, seg)
    assert list(table.columns) == ["Stage 1", "Stage 2", "chance (pixel share)"]
    assert table.loc["gripper", "Stage 1"] == 1.0
    assert table.loc["target", "Stage 2"] == pytest.approx(0.75)
    assert table.loc["table", "chance (pixel share)"] == pytest.approx(14 / 16)
    assert views.peaks_text(maps, seg) == "Peak on: Stage 1: gripper; Stage 2: target"
    assert views.masses_text(on_target, seg) == " · target 0.75 · gripper 0.25"
    assert views.masses_text(on_target, None) == ""


def test_the_swaps_target_is_the_object_its_instruction_names():
    """On a push-the-pumpkin frame the pumpkin is the segmented target; under the carrot's
    instruction the carrot is named (in 'other', with the green block), and an object the
    scene lacks is said to be missing: the pumpkin's mass is never called the carrot's."""
    seg = np.full((4, 4), TABLE, np.uint8)
    seg[0, 0], seg[3, 3], seg[1, 1] = GRIPPER, TARGET, CAT["other"]
    m = np.zeros((4, 4), np.float32)
    m[3, 3], m[1, 1], m[0, 0] = 2.0, 1.0, 1.0
    task = "push_pumpkin_left"
    own = TASKS[task].instructions[0]
    assert views.masses_text(m, seg, own, task) == " · pumpkin (the target) 0.50 · gripper 0.25"
    assert views.masses_text(m, seg, own.upper() + " ", task).startswith(" · pumpkin (the target)")
    carrot = views.masses_text(m, seg, "put the carrot on the plate", task)
    assert carrot.startswith(" · carrot: in 'other' with green_block, 0.25 together")
    assert "0.50" not in carrot
    assert views.masses_text(m, seg, "put the spoon on the towel", task) == \
        " · spoon: not in this scene · gripper 0.25"
    # a text no task has, or an episode of no known task: the segmented target, so named
    assert views.masses_text(m, seg, "wave hello", task) == " · target 0.50 · gripper 0.25"
    assert views.masses_text(m, seg, own, "") == " · target 0.50 · gripper 0.25"
    assert views.instructed_object("put the carrot on the plate") == "carrot"
    assert views.instructed_object("wave hello") is None


def test_a_swaps_two_maps_share_one_scale_per_model_and_their_own_per_map():
    a = np.ones((4, 4), np.float32)
    b = 4 * np.ones((4, 4), np.float32)
    per_map = views.swap_maps([a, b], "per_map")
    assert per_map[0].max() == pytest.approx(1.0) and per_map[1].max() == pytest.approx(1.0)
    shared = views.swap_maps([a, b], "shared")
    assert shared[1].max() == pytest.approx(1.0)
    assert shared[0].max() == pytest.approx(0.25)  # the weaker map stays weaker
    moved = np.zeros((4, 4), np.float32)
    moved[0, 0] = 1.0
    assert views.swap_shift([a, a]) == 0.0
    assert views.swap_shift([a, moved]) == pytest.approx(15 / 16)


def test_the_claim_caption_reads_each_models_lift_over_chance_with_its_interval():
    summary = pd.DataFrame([
        {"model": m, "category": c, "share": s, "lo": s / 2, "hi": s * 2, "chance": ch}
        for m, shares in (("Stage 1", (0.3, 0.5)), ("Stage 2", (0.6, 0.1)))
        for c, s, ch in zip(("gripper", "target"), shares, (0.04, 0.02), strict=True)])
    assert views.claim_text(summary) == (
        "Share ÷ chance: gripper Stage 1 ×7.5 [3.8, 15.0], Stage 2 ×15.0 [7.5, 30.0]; "
        "target Stage 1 ×25.0 [12.5, 50.0], Stage 2 ×5.0 [2.5, 10.0]")
    assert views.few_episodes_note(2).startswith(" Over 2 episodes the intervals")
    assert views.few_episodes_note(views.FIRM_EPISODES) == ""


def test_the_probe_table_shows_phis_pooled_map_per_target_and_model():
    table = pd.DataFrame([
        {"model": m, "features": f, "target": t, "r2": r}
        for m, f, t, r in (("s1", "phi_pooled", "ee_pos", 0.9), ("s2", "phi_pooled", "ee_pos",
                           0.5), ("s1", "phi_pooled", "action", 0.2),
                           ("s1", "readout", "ee_pos", -1.0))])
    shown = probes.phi_r2_table(table)
    assert shown.loc["ee_pos", "s1"] == 0.9 and shown.loc["ee_pos", "s2"] == 0.5
    assert shown.loc["action", "s1"] == 0.2 and np.isnan(shown.loc["action", "s2"])
    assert -1.0 not in shown.to_numpy()


def test_probe_episodes_are_the_instructed_ones_with_segmentation(tmp_path):
    write_episode(tmp_path, approaching(), name="a")
    write_episode(tmp_path, approaching(seg=False), name="b")
    write_episode(tmp_path, approaching(instruction=""), name="c")
    assert [p.name for p in probes.probe_episodes(tmp_path)] == ["a"]


def test_titles_default_to_the_role_or_the_policys_name_and_escape_dollars():
    native = CheckpointEntry(Path("/ws/checkpoints/s2.safetensors"), "checkpoints/s2", "bc")
    spec = CheckpointEntry(Path("x"), "qwen_fast:/models/tap-3b/", views.SPEC_STAGE)
    assert views.default_title("stage2", native) == "Stage 2 (instruction)"
    assert views.default_title("stage1", spec) == "tap-3b (next frame)"
    assert views.default_title("bc", spec) == "tap-3b (instruction)"
    assert views.typed_title("  TAP ($5k)  ", "stage2", native) == r"TAP (\$5k)"
    assert views.typed_title("  ", "stage2", native) == "Stage 2 (instruction)"
    assert views.missing_defaults({"stage1": native, "stage2": None, "bc": None}) == [
        "Stage 2 (instruction)"]
    assert views.reads_instruction("bc") and not views.reads_instruction("stage1")


def test_a_signature_changes_with_the_settings_and_the_checkpoints_version(tmp_path):
    weights = tmp_path / "s1.safetensors"
    weights.write_bytes(b"0")
    chosen = {"stage1": CheckpointEntry(weights, "s1.safetensors", "inverse_dynamics")}
    first = views.signature(chosen, AttentionConfig(), "x")
    assert views.signature(chosen, AttentionConfig(), "x") == first
    assert views.signature(chosen, AttentionConfig(smoothgrad_samples=4), "x") != first
    assert views.signature(chosen, AttentionConfig(), "y") != first
    assert views.entry_ref(chosen["stage1"]) == (str(weights), weights.stat().st_mtime)


def test_an_export_names_the_live_scene_or_the_episode_folder():
    assert views.episode_name(("live", "put_carrot_on_plate", "standard", 0, 0, 128)) == (
        "standard")
    assert views.episode_name(("episode", "/ws/datasets/d/episodes/demo-003", 1.0)) == (
        "demo-003")
