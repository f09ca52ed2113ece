"""The README's results block is what `tap report --markdown` gives on the fixtures, so the
numbers it prints cannot drift from the stores."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from tap_core.evaluation.tables import (
    REPORT_BEGIN,
    REPORT_END,
    default_split,
    report_markdown,
    suggestion_shares_markdown,
)
from tap_core.store import read_results
from tap_core.workspace import FIXTURES

README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.mark.skipif(not (FIXTURES / "results.db").is_file(), reason="fixtures not produced yet")
def test_readme_block_equals_report_markdown_on_the_fixtures():
    text = README.read_text()
    assert text.count(REPORT_BEGIN) == 1 and text.count(REPORT_END) == 1
    block = text.split(REPORT_BEGIN, 1)[1].split(REPORT_END, 1)[0].strip()
    df = read_results(f"sqlite:///{FIXTURES / 'results.db'}")
    assert block == report_markdown(df, FIXTURES / "paper", split=default_split(df)).strip()
    fails = df[~df["success"].astype(bool) & (df["model"] != "expert")]
    decided = fails["suggestion_category"].isin(["execution", "semantic"]).sum()
    assert f"of the {decided} decided policy failures" in block  # unclear left out of shares
    assert "In all, 32 MB" not in text and "25% of the 334" not in text


def test_suggestion_shares_leave_unclear_out():
    df = pd.DataFrame({"model": ["a"] * 5 + ["expert"], "success": [False] * 6,
                       "suggestion_category": ["execution", "semantic", "semantic", "semantic",
                                               "unclear", "execution"]})
    text = suggestion_shares_markdown(df)
    assert "| all | 1 | 3 | 1 | 25% | 75% |" in text  # 1 / (1 + 3), the expert left out
    assert "of the 4 decided policy failures" in text and "1 of 5 are unclear" in text


def test_report_rewrites_only_the_block_of_a_readme(tmp_path):
    from tap_core.cli import main
    from tap_core.errors import ConfigError
    from tap_core.evaluation.tables import replace_report_block

    readme = tmp_path / "README.md"
    readme.write_text(f"# Title\n\n{REPORT_BEGIN}\nold numbers\n{REPORT_END}\n\nafter\n")
    assert main(["report", "--readme", str(readme)]) == 0
    text = readme.read_text()
    df = read_results(f"sqlite:///{FIXTURES / 'results.db'}")
    block = report_markdown(df, FIXTURES / "paper", split=default_split(df)).strip()
    assert text == f"# Title\n\n{REPORT_BEGIN}\n{block}\n{REPORT_END}\n\nafter\n"
    readme.write_text("no markers here")
    with pytest.raises(ConfigError, match="must hold"):
        replace_report_block("no markers here", "x")
    assert main(["report", "--readme", str(readme)]) == 2
    assert readme.read_text() == "no markers here"  # a refused write changes nothing
