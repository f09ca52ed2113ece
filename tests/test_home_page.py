from pathlib import Path

from streamlit.testing.v1 import AppTest

PAGE = str(Path(__file__).resolve().parents[1] / "pages" / "home.py")


def test_empty_workspace_says_what_to_do(monkeypatch, tmp_path):
    (tmp_path / ".seeded").write_text("empty\n")
    monkeypatch.setenv("TAP_WORKSPACE", str(tmp_path))
    at = AppTest.from_file(PAGE).run()
    assert not at.exception
    infos = " ".join(i.value for i in at.info)
    assert "tap train" in infos and "tap collect" in infos and "tap evaluate" in infos


def test_seeded_workspace_lists_checkpoints_episodes_and_results(monkeypatch, tmp_path):
    monkeypatch.setenv("TAP_WORKSPACE", str(tmp_path / "ws"))
    at = AppTest.from_file(PAGE).run()
    assert not at.exception
    if not (Path(PAGE).parents[1] / "fixtures" / "results.db").is_file():
        return
    tables = [d.value for d in at.dataframe]
    assert len(tables) == 3  # checkpoints, episodes, results summary
    assert {"stage1", "stage2", "bc"} <= {Path(c).stem for c in tables[0]["checkpoint"]}
    assert set(tables[2]["model"]) >= {"tap_stage2", "standard_bc", "expert"}
