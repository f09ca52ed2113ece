"""Taxonomy, rollout traces, video import (bad files listed with reasons) and `tap labels`."""

from __future__ import annotations

import json

import imageio.v3 as iio
import numpy as np
import pytest

from tap_core import taxonomy as failures
from tap_core.cli import main
from tap_core.data.trace import Trace, TraceRecorder, load_trace, save_trace
from tap_core.errors import DataError, LabelStoreError
from tap_core.failures import queue as labelling
from tap_core.failures.video_import import import_videos, probe_video
from tap_core.store import LabelStore
from tests.failure_fixtures import build_store, make_trace, write_video


def test_taxonomy_order_keys_and_validation():
    assert failures.CATEGORIES == ("execution", "semantic", "unclear")
    assert [c.key for c in failures.CHOICES] == list("1234567890") + ["U"]
    assert failures.CHOICES[0].title == "1 execution / slip"
    assert failures.SUBTYPES["execution"] == (
        "slip",
        "pre_grasp_misalignment",
        "depth_misjudgement",
        "poor_contact",
        "dropped_in_transport",
    )
    assert len(failures.SUBTYPES["semantic"]) == 5 and failures.SUBTYPES["unclear"] == ()
    assert "slipped" in failures.describe("execution", "slip")
    with pytest.raises(LabelStoreError, match="allowed: slip"):
        failures.validate("execution", "freezing")
    with pytest.raises(LabelStoreError, match="execution, semantic, unclear"):
        failures.validate("bad", None)
    assert sum(failures.PAPER_SHARES.values()) == pytest.approx(1.0)


def test_trace_save_load_round_trip(tmp_path):
    trace = make_trace("dropped")
    trace.meta = {"seed": 3}
    path = save_trace(trace, tmp_path / "a" / "ep.npz")
    assert path.with_suffix(".json").is_file()
    back = load_trace(path)
    assert back.roles == trace.roles and back.instruction == trace.instruction
    assert back.meta == {"seed": 3} and back.num_steps == 20
    np.testing.assert_array_equal(back.ee_pos, trace.ee_pos)
    np.testing.assert_array_equal(back.gripper_cmd, trace.gripper_cmd)
    for name in trace.object_pos:
        np.testing.assert_array_equal(back.object_pos[name], trace.object_pos[name])
        np.testing.assert_array_equal(back.finger_contacts[name], trace.finger_contacts[name])
        assert back.finger_contacts[name].dtype == bool


def test_trace_validation_names_the_bad_field():
    good = make_trace("freeze")
    with pytest.raises(DataError, match=r"ee_pos has shape \(20, 3\), expected \(21, 3\)"):
        Trace(
            t=good.t,
            ee_pos=good.ee_pos[:-1],
            gripper_opening=good.gripper_opening,
            gripper_cmd=good.gripper_cmd,
            object_pos={},
            finger_contacts={},
            roles={},
        )
    with pytest.raises(DataError, match="role 'goal'"):
        Trace(
            t=good.t,
            ee_pos=good.ee_pos,
            gripper_opening=good.gripper_opening,
            gripper_cmd=good.gripper_cmd,
            object_pos={},
            finger_contacts={},
            roles={"x": "goal"},
        )


def test_trace_recorder_builds_from_diagnostics():
    rec = TraceRecorder("carrot", "put the carrot on the plate", control_hz=5)

    def diag(k):
        return {
            "ee_pos": np.array([0.3, 0.0, 0.2 - 0.01 * k]),
            "gripper_opening": 0.07,
            "object_pos": {"carrot": np.zeros(3)},
            "finger_contacts": {"carrot": (k > 1, False)},
            "roles": {"carrot": "target"},
        }

    rec.start(diag(0))
    for k in range(1, 4):
        rec.step(np.r_[np.zeros(6), -1.0], diag(k))
    trace = rec.finish(seed=1)
    assert trace.num_steps == 3 and trace.t[-1] == pytest.approx(0.6)
    assert trace.gripper_cmd.tolist() == [-1.0, -1.0, -1.0]
    assert trace.finger_contacts["carrot"][:, 0].tolist() == [False, False, True, True]
    with pytest.raises(DataError, match="start called twice"):
        rec.start(diag(0))


def test_video_import_lists_bad_files_and_imports_the_rest(tmp_path):
    src = tmp_path / "robot"
    write_video(src / "good.mp4")
    write_video(src / "sub" / "second.mp4", seed=1)
    (src / "empty.mp4").write_bytes(b"")
    (src / "corrupt.mp4").write_bytes(b"\x00\x00\x00\x18ftypisom" + bytes(range(256)) * 8)
    (src / "notes.txt").write_text("not a video")
    meta = tmp_path / "meta.csv"
    meta.write_text(
        "file,model,task,success,operator\ngood.mp4,real-tap,pumpkin_left,0,alice\n"
        "missing.mp4,real-tap,pumpkin_left,0,bob\n"
    )
    store = LabelStore(f"sqlite:///{tmp_path / 'ws' / 'results.db'}")
    rep = import_videos(store, src, tmp_path / "ws" / "imported_videos", meta)
    assert sorted(name for name, _ in rep.imported) == ["good.mp4", "sub/second.mp4"]
    reasons = dict(rep.skipped)
    assert reasons["empty.mp4"] == "empty file (0 bytes)"
    assert reasons["corrupt.mp4"].startswith("corrupt or unreadable video")
    assert reasons["notes.txt"].startswith("not a video file")
    assert reasons["missing.mp4"] == "listed in the metadata CSV but not found"
    good = store.episode(dict(rep.imported)["good.mp4"])
    assert (good["source"], good["model"], good["task"], good["success"]) == (
        "import",
        "real-tap",
        "pumpkin_left",
        False,
    )
    assert good["extras"]["operator"] == "alice"
    video = labelling.resolve_media(store, good["video"])
    assert video is not None and labelling.frame_count(video) == 6
    assert labelling.read_frame(video, 2).shape == (64, 64, 3)
    # a non-H.264 video is re-encoded to H.264 so that browsers play it
    iio.imwrite(tmp_path / "mpeg4.mp4", iio.imread(src / "good.mp4"), fps=5, codec="mpeg4")
    (src / "other").mkdir()
    (tmp_path / "mpeg4.mp4").rename(src / "other" / "old_codec.mp4")
    assert probe_video(src / "other" / "old_codec.mp4")[0]["codec"].startswith("mpeg4")
    rep2 = import_videos(store, src, tmp_path / "ws" / "imported_videos")
    assert [name for name, _ in rep2.imported] == ["other/old_codec.mp4"]
    ep = store.episode(rep2.imported[0][1])
    info, _ = probe_video(labelling.resolve_media(store, ep["video"]))
    assert info["codec"].startswith("h264")
    again = import_videos(store, src, tmp_path / "ws" / "imported_videos")
    assert again.imported == [] and "already imported" in dict(again.skipped)["good.mp4"]


def test_the_failure_queue_filters_by_label_state_disagreement_model_and_annotator(tmp_path):
    store = build_store(tmp_path)
    queue = labelling.failure_queue(store)
    assert queue.id.tolist() == [1, 2, 3]  # the successful episode 4 is not a failure
    store.add_label(1, "ann", "semantic", "wrong_object")
    store.add_label(1, "bob", "execution", "slip")
    flt = labelling.QueueFilter
    assert labelling.failure_queue(store, flt(status="unlabelled")).id.tolist() == [2, 3]
    assert labelling.failure_queue(store, flt(status="disagree")).id.tolist() == [1]
    assert labelling.failure_queue(store, flt(model="bc")).id.tolist() == [2]
    assert labelling.failure_queue(
        store, flt(status="unlabelled", annotator="carol")
    ).id.tolist() == [1, 2, 3]
    fig = labelling.trace_figure(load_trace(tmp_path / "videos" / "ep0.npz"), frame=5)
    assert len(fig.axes) == 3


def test_cli_export_import_stats(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("TAP_WORKSPACE", str(tmp_path / "ws"))
    store = build_store(tmp_path)
    url = store.url
    store.add_label(1, "ann", "semantic", "wrong_object", onset_frame=12, suggestion_shown=False)
    store.add_label(2, "ann", "execution", "pre_grasp_misalignment", suggestion_shown=False)
    out = tmp_path / "out.json"
    assert main(["labels", "export", "--store", url, "--out", str(out)]) == 0
    assert len(json.loads(out.read_text())["episodes"]) == 4
    other = f"sqlite:///{tmp_path / 'other.db'}"
    assert main(["labels", "import", str(out), "--store", other]) == 0
    assert "4 added, 0 matched; labels: 2 added" in capsys.readouterr().out
    assert main(["labels", "stats", "--store", other, "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["counts"]["labelled_episodes"] == 2
    assert stats["overall"][0]["execution_share"] == pytest.approx(0.5)
    assert stats["suggestion_kappa"]["n"] == 2  # blind labels, and they stayed blind on import
    assert main(["labels", "stats", "--store", other]) == 0
    assert "paper: 25% execution" in capsys.readouterr().out
    assert main(["labels", "import", str(tmp_path / "nope.json"), "--store", other]) == 2
    write_video(tmp_path / "real" / "a.mp4")
    (tmp_path / "real" / "b.mp4").write_text("garbage")
    assert main(["labels", "import", str(tmp_path / "real"), "--store", other]) == 0
    out = capsys.readouterr().out
    assert "skipped b.mp4: corrupt or unreadable video" in out and "1 imported, 1 skipped" in out
    assert (tmp_path / "ws" / "imported_videos").is_dir()
