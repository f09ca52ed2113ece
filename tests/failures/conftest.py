"""What the label-file tests share: a store in a fresh workspace with one failure episode."""

from __future__ import annotations

import pytest

from tap_core.store import LabelStore
from tap_core.workspace import mark_seeded


@pytest.fixture
def store(tmp_path, monkeypatch):
    """`<tmp>/ws/results.db` (the workspace of TAP_WORKSPACE) holding episode e1, a failure."""
    ws = tmp_path / "ws"
    ws.mkdir()
    mark_seeded(ws)
    monkeypatch.setenv("TAP_WORKSPACE", str(ws))
    s = LabelStore(f"sqlite:///{ws / 'results.db'}")
    s.add_episode(uid="e1", model="tap", success=False, video="videos/e1.mp4")
    yield s
    s.close()
