"""Evaluation rollouts out as a LeRobot v3.0 dataset: replayed frames and the stored actions,
with the failure label and the suggestion as episode-level columns."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq

from tap_core.cli import main
from tap_core.data.episode import list_episodes, read_episode
from tap_core.data.lerobot import import_lerobot
from tap_core.data.trace import load_trace
from tap_core.store import LabelStore
from tests.evaluation.test_replay import make_workspace


def test_failed_rollouts_export_with_their_labels(tmp_path, monkeypatch, capsys):
    root, eps = make_workspace(tmp_path / "ws", ids=(67, 168))
    monkeypatch.setenv("TAP_WORKSPACE", str(root))
    url = f"sqlite:///{root / 'results.db'}"
    store = LabelStore(url)
    store.add_label(67, "ann", "execution", "slip", onset_frame=10)
    store.close()
    out = tmp_path / "rollouts"
    assert main(["data", "export-lerobot", "--store", url, "--out", str(out),
                 "--failures-only"]) == 0, capsys.readouterr().err
    assert "left out" in capsys.readouterr().out  # the failures without a trace here
    table = pq.read_table(next((out / "meta" / "episodes").rglob("*.parquet"))).to_pylist()
    by_id = {json.loads(row["tap.meta"])["episode_id"]: row for row in table}
    assert set(by_id) == {67, 168}
    assert by_id[67]["tap.failure_category"] == "execution"
    assert by_id[67]["tap.failure_subtype"] == "slip" and by_id[67]["tap.failure_onset"] == 10
    assert by_id[168]["tap.failure_category"] == "" and by_id[168]["tap.suggestion"]
    back = [read_episode(p) for p in import_lerobot(out, tmp_path / "back")]
    for ep in back:
        trace = load_trace(root / eps[ep.meta["episode_id"]]["trace"])
        np.testing.assert_allclose(ep.actions, trace.actions, atol=1e-6)
        assert ep.meta["success"] is False and ep.source == "rollout"
    assert len(list_episodes(tmp_path / "back")) == 2


def test_export_needs_episodes_or_a_store(tmp_path, capsys):
    assert main(["data", "export-lerobot", "--out", str(tmp_path / "x")]) == 2
    assert "give either --episodes" in capsys.readouterr().err
