"""Page tests run each page to the end in one AppTest run, so a replay's background render is
waited for (workbench.replay_panel.WAIT_S) unless a test asks for the pending view."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _replays_shown_in_one_run(monkeypatch):
    from workbench import replay_panel

    monkeypatch.setattr(replay_panel, "WAIT_S", 300.0)
