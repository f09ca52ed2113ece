"""TAP_REQUIRE turns a named skip into a failure (CI proves the optional tests ran)."""

import pytest

from tests.conftest import require_or_skip


def test_skip_without_and_failure_with_tap_require(monkeypatch):
    monkeypatch.delenv("TAP_REQUIRE", raising=False)
    with pytest.raises(pytest.skip.Exception, match="no server"):
        require_or_skip("postgres", "no server")
    monkeypatch.setenv("TAP_REQUIRE", "browser, Postgres ,ray")
    with pytest.raises(pytest.fail.Exception, match="TAP_REQUIRE requires 'postgres'.*no server"):
        require_or_skip("postgres", "no server")
    with pytest.raises(pytest.skip.Exception):
        require_or_skip("gpu", "not named")
