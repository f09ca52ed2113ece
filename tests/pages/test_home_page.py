from pathlib import Path

import pytest

from tap_core.workspace import FIXTURES, mark_seeded
from tests.conftest import run_app

PAGE = str(Path(__file__).resolve().parents[2] / "pages" / "home.py")


def test_empty_workspace_says_what_to_do(monkeypatch, tmp_path):
    mark_seeded(tmp_path)
    at = run_app(monkeypatch, PAGE, tmp_path)
    assert not at.exception
    infos = " ".join(i.value for i in at.info)
    assert "tap train" in infos and "tap collect" in infos and "tap evaluate" in infos


def test_seeded_workspace_lists_checkpoints_episodes_and_results(monkeypatch, tmp_path):
    at = run_app(monkeypatch, PAGE, tmp_path / "ws")
    assert not at.exception
    if not (FIXTURES / "results.db").is_file():
        return
    tables = [d.value for d in at.dataframe]
    assert len(tables) == 3  # checkpoints, episodes, results summary
    assert {"stage1", "stage2", "bc"} <= {Path(c).stem for c in tables[0]["checkpoint"]}
    assert set(tables[2]["model"]) >= {"tap_stage2", "standard_bc", "expert"}


def test_only_tap_stores_are_listed_and_other_databases_are_not_touched(tmp_path):
    import sqlite3

    from tap_core import inventory
    from tap_core.store import LabelStore

    foreign = tmp_path / "notes.db"
    with sqlite3.connect(foreign) as conn:
        conn.execute("CREATE TABLE notes (x TEXT)")
    (tmp_path / "broken.db").write_bytes(b"not a database")
    LabelStore(f"sqlite:///{tmp_path / 'results.db'}").close()
    before = foreign.read_bytes()
    assert inventory.results_stores(tmp_path) == [tmp_path / "results.db"]
    assert foreign.read_bytes() == before  # listing wrote nothing into the other database
    assert inventory.results_summary(tmp_path / "results.db").empty


def test_a_lerobot_dataset_in_the_workspace_imports_with_one_click(monkeypatch, tmp_path):
    import numpy as np

    from tap_core.data.episode import list_episodes, read_episode
    from tap_core.data.lerobot import export_lerobot
    from tests.conftest import square_episode

    root = tmp_path / "ws"
    (root).mkdir()
    mark_seeded(root)
    rng = np.random.default_rng(0)
    eps = [square_episode(rng, instruction="move the square", source="expert", task="square")
           for _ in range(3)]
    export_lerobot(eps, root / "incoming" / "my_robot", codec="h264")
    at = run_app(monkeypatch, PAGE, root)
    assert not at.exception
    at.button(key="import:incoming/my_robot").click().run()
    assert not at.exception and not at.error
    assert "Imported 3 episodes" in " ".join(s.value for s in at.success)
    back = [read_episode(p) for p in list_episodes(root / "datasets" / "my_robot")]
    assert [b.instruction for b in back] == ["move the square"] * 3
    np.testing.assert_array_equal(back[0].actions, eps[0].actions)
    # queued for labelling (the default): three imported items with videos, outcome unknown
    assert "3 are in the failure queue" in " ".join(s.value for s in at.success)
    from tap_core.failures.queue import failure_queue, resolve_media
    from tap_core.store import LabelStore

    store = LabelStore(f"sqlite:///{root / 'results.db'}")
    queue = failure_queue(store)
    assert list(queue["source"]) == ["import"] * 3
    first = store.episode(int(queue["id"].iloc[0]))
    assert first["success"] is None and resolve_media(store, first["video"]).is_file()
    store.add_label(first["id"], "ann", "execution", "slip", onset_frame=2)
    store.close()


def test_a_labelled_imported_episode_exports_back_to_lerobot_with_its_label(tmp_path):
    import numpy as np

    from tap_core.data.lerobot import export_lerobot, import_lerobot, read_lerobot_info
    from tap_core.evaluation.lerobot_export import export_rollouts
    from tap_core.failures.lerobot_queue import queue_episodes
    from tap_core.store import LabelStore
    from tests.conftest import square_episode

    rng = np.random.default_rng(1)
    export_lerobot([square_episode(rng, instruction="move it", source="expert", task="sq")
                    for _ in range(2)], tmp_path / "incoming" / "bot", codec="h264")
    written = import_lerobot(tmp_path / "incoming" / "bot", tmp_path / "datasets" / "bot")
    store = LabelStore(f"sqlite:///{tmp_path / 'results.db'}")
    ids = [i for _, i in queue_episodes(store, written, tmp_path / "videos", tmp_path)]
    assert [i for _, i in queue_episodes(store, written, tmp_path / "videos", tmp_path)] == ids
    store.add_label(ids[1], "ann", "semantic", "wrong_object")
    out, skipped = export_rollouts(store, [tmp_path], tmp_path / "labelled")
    store.close()
    assert skipped == [] and read_lerobot_info(out)["episodes"] == 2
    back = import_lerobot(out, tmp_path / "again")
    from tap_core.data.episode import read_episode

    cols = [read_episode(p).meta["lerobot"]["columns"] for p in back]
    assert [c.get("tap.failure_category") for c in cols] == ["", "semantic"]
    assert [c.get("tap.failure_subtype") for c in cols] == ["", "wrong_object"]
    outside = tmp_path.parent / "elsewhere"
    with pytest.raises(Exception, match="outside"):
        queue_episodes(LabelStore(f"sqlite:///{tmp_path / 'o.db'}"), [outside], tmp_path, tmp_path)


def test_a_typed_dataset_path_outside_the_workspace_is_refused(monkeypatch, tmp_path):
    (tmp_path / "ws").mkdir()
    mark_seeded(tmp_path / "ws")
    from streamlit.testing.v1 import AppTest

    monkeypatch.setenv("TAP_WORKSPACE", str(tmp_path / "ws"))
    at = AppTest.from_file(PAGE, default_timeout=60).run()
    at.text_input(key="lerobot_path").input("../elsewhere").run()
    assert not at.exception
    assert any("outside the workspace" in e.value for e in at.error)
    for typed, why in (("incoming/a\x00b", "holds a NUL"), ("x" * 300, "longer than 255")):
        at.text_input(key="lerobot_path").input(typed).run()
        assert not at.exception
        assert [e.value for e in at.error if why in e.value]
    assert not any(str(tmp_path) in e.value for e in at.error)  # named inside the workspace


def test_checkpoints_list_a_vla_folder_once_with_its_spec_and_survive_a_broken_sidecar(
        tmp_path):
    from tap_core import inventory

    vla = tmp_path / "models" / "tap-tiny"
    vla.mkdir(parents=True)
    (vla / "config.json").write_text('{"model_type": "qwen2_5_vl"}')
    for name in ("model-00001.safetensors", "model-00002.safetensors"):
        (vla / name).write_bytes(b"x" * 1000)
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "a.safetensors").write_bytes(b"x")
    (tmp_path / "ckpt" / "a.json").write_text('{"stage": "inverse_dynamics", "provenance"')
    table = inventory.checkpoints(tmp_path)
    rows = {r.checkpoint: r for r in table.itertuples()}
    assert set(rows) == {"models/tap-tiny/", "ckpt/a.safetensors"}
    assert rows["models/tap-tiny/"].kind == "VLA folder"
    assert "qwen_fast:models/tap-tiny" in rows["models/tap-tiny/"].stage
    assert rows["models/tap-tiny/"].MB == 0.0  # 2 kB, rounded to 10 kB
    assert rows["ckpt/a.safetensors"].kind == "TAP"
    assert rows["ckpt/a.safetensors"].stage == "? (no readable sidecar)"


def test_results_summary_keeps_runs_apart_and_names_one_checkpoint_once(tmp_path):
    import shutil

    from tap_core import inventory
    from tap_core.store import LabelStore

    (tmp_path / "checkpoints").mkdir()
    for name in ("stage2", "copy_of_stage2", "bc"):  # the copy: the same weights, another path
        for suffix in (".safetensors", ".json"):
            src = FIXTURES / "checkpoints" / f"{'bc' if name == 'bc' else 'stage2'}{suffix}"
            shutil.copy(src, tmp_path / "checkpoints" / f"{name}{suffix}")
    store = LabelStore(f"sqlite:///{tmp_path / 'results.db'}")
    rows = [("tap_stage2", "stage2", "standard", "test", {}, True),
            ("tap_stage2", "stage2", "standard", "test", {}, False),
            ("stage2", "copy_of_stage2", "standard", None, {"interactive": True}, True),
            ("tap_stage2", "stage2", "camera.azimuth=-30", "test", {}, False),
            ("standard_bc", "bc", "standard", "test", {}, True)]
    for i, (model, ckpt, scenario, split, extras, ok) in enumerate(rows):
        store.add_episode(model=model, checkpoint=f"checkpoints/{ckpt}.safetensors",
                          task="push_pumpkin_left", scenario=scenario, split=split,
                          seed=30000 + i if split else i, success=ok, partial=ok, extras=extras)
    store.close()
    table = inventory.results_summary(tmp_path / "results.db")
    got = {(r.run, r.split, r.model, r.scenario): (r.episodes, r._8) for r in
           table.itertuples()}
    assert got == {("protocol", "test", "standard_bc", "standard"): (1, 100.0),
                   ("protocol", "test", "tap_stage2", "standard"): (2, 50.0),
                   ("sweep", "test", "tap_stage2", "camera.azimuth=-30"): (1, 0.0),
                   ("interactive", "unsplit", "tap_stage2", "standard"): (1, 100.0)}
    assert set(table[table.model == "tap_stage2"]["aliases"]) == {"stage2"}
    assert list(table["run"]) == ["protocol", "protocol", "sweep", "interactive"]
