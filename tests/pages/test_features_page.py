"""AppTest of pages/features.py on a workspace seeded from fixtures/: the fixture dictionaries'
reconstruction, a feature's top frames (rendered again from the stored episodes) with its
map, its correlations and generality, and an ablated run beside the unsteered one."""

from __future__ import annotations

from pathlib import Path

import pytest

from tap_core.workspace import FIXTURES
from tests.conftest import run_app

PAGE = str(Path(__file__).resolve().parents[2] / "pages" / "features.py")


@pytest.fixture(scope="module")
def seeded(tmp_path_factory):
    if not (FIXTURES / "features" / "reconstruction.csv").is_file():
        pytest.fail("fixtures/features holds no dictionaries (docs/fixtures.md)")
    return tmp_path_factory.mktemp("ws")


def test_the_page_shows_a_feature_and_a_steered_run(monkeypatch, seeded):
    at = run_app(monkeypatch, PAGE, seeded)
    assert not at.exception, [e.message for e in at.exception]
    assert [e.value for e in at.error] == []
    assert at.selectbox[0].value == "tap_stage2" and at.selectbox[1].value == "phi_map"
    fve = next(m for m in at.metric if m.label == "Fraction of variance explained")
    assert 0.0 < float(fve.value) <= 1.0
    assert len(at.get("image")) >= 1  # the top frames, the map over them
    at.toggle(key="steer_ablate").set_value(True).run()
    at.button[0].click().run()
    assert not at.exception, [e.message for e in at.exception]
    assert [e.value for e in at.error] == []
    shown = at.dataframe[-1].value
    assert list(shown["run"])[0] == "unsteered" and "ablate" in list(shown["run"])[1]
