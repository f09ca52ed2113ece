"""`tap data queue DATASET`: the Workspace page's import-and-queue from the command line."""

from __future__ import annotations

import numpy as np

from tap_core.cli import main
from tap_core.data.episode import list_episodes, read_episode
from tap_core.data.lerobot import export_lerobot
from tap_core.failures.queue import failure_queue, resolve_media
from tap_core.store import LabelStore
from tap_core.workspace import mark_seeded
from tests.conftest import square_episode


def test_queue_imports_a_dataset_and_puts_each_episode_in_the_failure_queue_once(
        monkeypatch, tmp_path, capsys):
    root = tmp_path / "ws"
    root.mkdir()
    mark_seeded(root)
    monkeypatch.setenv("TAP_WORKSPACE", str(root))
    rng = np.random.default_rng(0)
    eps = [square_episode(rng, instruction=f"move square {i}", source="expert", task="square")
           for i in range(3)]
    export_lerobot(eps, root / "incoming" / "bot", codec="h264")

    assert main(["data", "queue", str(root / "incoming" / "bot")]) == 0
    out = capsys.readouterr().out
    assert f"imported 3 episodes into {root / 'datasets' / 'bot'}" in out
    assert "3 are in the failure queue" in out
    back = [read_episode(p) for p in list_episodes(root / "datasets" / "bot")]
    assert [b.instruction for b in back] == [f"move square {i}" for i in range(3)]
    np.testing.assert_array_equal(back[1].actions, eps[1].actions)

    store = LabelStore(f"sqlite:///{root / 'results.db'}")
    try:
        queue = failure_queue(store)
        assert list(queue["source"]) == ["import"] * 3
        stored = [store.episode(int(i)) for i in queue["id"]]
        assert sorted(e["instruction"] for e in stored) == [f"move square {i}" for i in range(3)]
        assert all(e["success"] is None for e in stored)  # the dataset records no outcome
        assert all(resolve_media(store, e["video"]).parent == root / "imported_videos" / "bot"
                   for e in stored)
        ids = sorted(queue["id"])
    finally:
        store.close()

    # again: the import refuses the episodes it already holds, and the queue stays as it was
    assert main(["data", "queue", str(root / "incoming" / "bot")]) == 2
    assert "imported into bot/episodes already" in capsys.readouterr().err
    store = LabelStore(f"sqlite:///{root / 'results.db'}")
    try:
        assert sorted(failure_queue(store)["id"]) == ids
    finally:
        store.close()


def test_queue_into_another_store_leaves_the_workspace_store_alone(monkeypatch, tmp_path,
                                                                   capsys):
    root = tmp_path / "ws"
    root.mkdir()
    mark_seeded(root)
    monkeypatch.setenv("TAP_WORKSPACE", str(root))
    rng = np.random.default_rng(1)
    export_lerobot([square_episode(rng, instruction="move it", source="expert", task="sq")],
                   root / "incoming" / "one", codec="h264")
    other = f"sqlite:///{tmp_path / 'other.db'}"
    assert main(["data", "queue", str(root / "incoming" / "one"), "--store", other]) == 0
    assert "1 is in the failure queue" in capsys.readouterr().out
    store = LabelStore(other)
    try:
        assert list(failure_queue(store)["source"]) == ["import"]
    finally:
        store.close()
    assert not (root / "results.db").exists()


def test_queue_of_a_folder_that_is_no_dataset_is_one_error_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("TAP_WORKSPACE", str(tmp_path))
    mark_seeded(tmp_path)
    assert main(["data", "queue", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tap data: error:") and "info.json" in err
