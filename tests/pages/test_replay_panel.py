"""The replay panel under AppTest: a fixture failure replays at 384 px from both cameras and
is cached; toggles change the cached file; a refused replay falls back with a warning."""

from __future__ import annotations

from pathlib import Path

from tap_core.evaluation import replay as rp
from tap_core.video import read_mp4
from tap_core.workspace import FIXTURES
from tests.evaluation.test_replay import FIRST, MISFIT, make_workspace

PAGE = str(Path(__file__).resolve().parent / "replay_panel_page.py")


def _run(monkeypatch, root: Path, episode_id: int, onset=None):
    from streamlit.testing.v1 import AppTest

    monkeypatch.setenv("TAP_WORKSPACE", str(root))
    at = AppTest.from_file(PAGE, default_timeout=120)
    at.session_state["episode_id"] = episode_id
    at.session_state["onset"] = onset
    return at.run()


def test_panel_replays_at_384_from_both_cameras(monkeypatch, tmp_path) -> None:
    root, eps = make_workspace(tmp_path / "ws", ids=(FIRST,))
    rp._RECENT.clear()
    at = _run(monkeypatch, root, FIRST, onset=20)
    assert not at.exception and not at.warning and not at.error
    shown = at.session_state["rp:shown"]
    assert set(shown) == {rp.POLICY_CAMERA, rp.CLOSEUP}
    for path in shown.values():
        assert Path(path).parent == root / "replays"
        assert read_mp4(path).shape == (eps[FIRST]["steps"] + 1, 384, 384, 3)
    assert Path(shown[rp.CLOSEUP]).name.endswith("-384-arrow-gripper-onset20.mp4")
    assert any(f"rerun replay-{FIRST}.rrd" in c.value for c in at.caption)
    assert any("Replay from restored states." in c.value and "acts within" in c.value
               for c in at.caption)
    at.toggle(key="rp:arrow").set_value(False).run()
    assert Path(at.session_state["rp:shown"][rp.CLOSEUP]).name.endswith(
        "-384-gripper-onset20.mp4")
    at.select_slider(key="rp:size").set_value(256).run()
    assert read_mp4(at.session_state["rp:shown"][rp.POLICY_CAMERA]).shape[1:3] == (256, 256)


def test_panel_falls_back_to_the_stored_video(monkeypatch, tmp_path) -> None:
    root, eps = make_workspace(tmp_path / "ws", ids=(MISFIT,))
    video = Path(eps[MISFIT]["video"])
    (root / video).parent.mkdir(parents=True, exist_ok=True)
    (root / video).write_bytes((FIXTURES / video).read_bytes())
    at = _run(monkeypatch, root, MISFIT)
    assert not at.exception and not at.error
    assert any("replay refused" in w.value and "do not fit the scene" in w.value
               for w in at.warning)
    assert at.session_state["rp:shown"] == {"stored": str(root / video)}


def test_a_render_runs_in_the_background_and_the_script_run_ends(monkeypatch, tmp_path) -> None:
    """While the replay renders the script run ends with its progress shown (so the page's
    keys keep working); once it is done the next run shows the videos."""
    from workbench import replay_panel

    root, eps = make_workspace(tmp_path / "ws", ids=(FIRST,))
    rp._RECENT.clear()
    monkeypatch.setattr(replay_panel, "WAIT_S", 0.0)
    at = _run(monkeypatch, root, FIRST)
    assert not at.exception and not at.error
    assert "rp:shown" not in at.session_state
    job = rp.render_in_background(eps[FIRST], [root, FIXTURES], rp.DEFAULT_SIZE,
                                  rp.Overlays(arrow=True, gripper=True, onset=True))
    assert set(map(str, job.future.result(timeout=300).values())) == {
        str(p) for p in rp.video_paths(eps[FIRST], rp.DEFAULT_SIZE,
                                       rp.Overlays(arrow=True, gripper=True,
                                                   onset=True)).values()}
    assert job.done == job.total == eps[FIRST]["steps"]
    at.run()
    assert set(at.session_state["rp:shown"]) == {rp.POLICY_CAMERA, rp.CLOSEUP}
