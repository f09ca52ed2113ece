"""The generated blocks of the README and of docs/results.md are what `tap report` gives on the
fixtures (the table over training seeds from fixtures/comparisons in both, the one-run report
in docs/results.md), so the numbers they print cannot drift from the stores; and the README's
links into docs/ lead to files that exist."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd
import pytest

from tap_core.cli.report import seeds_block
from tap_core.evaluation.tables.report import (
    REPORT_BEGIN,
    REPORT_END,
    SEEDS_BEGIN,
    SEEDS_END,
    replace_report_block,
    report_markdown,
)
from tap_core.evaluation.tables.splits import default_split
from tap_core.evaluation.tables.suggestions import failure_subtypes, suggestion_shares_markdown
from tap_core.store import read_results
from tap_core.workspace import FIXTURES

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
RESULTS_DOC = REPO / "docs" / "results.md"
LINK = re.compile(r"\]\(([^)\s#]+)(?:#[^)]*)?\)")  # the target of a Markdown link, anchor dropped


def fixture_block() -> str:
    df = read_results(f"sqlite:///{FIXTURES / 'results.db'}")
    return report_markdown(df, FIXTURES / "paper", split=default_split(df), fixtures=FIXTURES).strip()


def block_of(path: Path, begin: str = REPORT_BEGIN, end: str = REPORT_END) -> str:
    text = path.read_text()
    assert text.count(begin) == 1 and text.count(end) == 1, path
    return text.split(begin, 1)[1].split(end, 1)[0].strip()


@pytest.mark.parametrize("path", [README, RESULTS_DOC], ids=["README.md", "docs/results.md"])
def test_the_seeds_table_equals_the_fixtures_seed_runs(path):
    block = block_of(path, SEEDS_BEGIN, SEEDS_END)
    assert block == seeds_block(FIXTURES / "comparisons").strip()
    assert "| push_pumpkin_left | TAP (Stage 2) |" in block and "6 seeds" in block


def test_the_readme_holds_the_seeds_table_and_leaves_the_one_run_report_to_the_docs():
    assert REPORT_BEGIN not in README.read_text()
    assert len(README.read_text().splitlines()) <= 150


@pytest.mark.skipif(not (FIXTURES / "results.db").is_file(), reason="fixtures not produced yet")
@pytest.mark.parametrize("path", [RESULTS_DOC], ids=["docs/results.md"])
def test_readme_block_equals_report_markdown_on_the_fixtures(path):
    block = block_of(path)
    assert block == fixture_block()
    df = read_results(f"sqlite:///{FIXTURES / 'results.db'}")
    fails = df[~df["success"].astype(bool) & (df["model"] != "expert")]
    decided = fails["suggestion_category"].isin(["execution", "semantic"]).sum()
    assert f"of the {decided} decided policy failures" in block  # unclear left out of shares
    text = path.read_text()
    assert "In all, 32 MB" not in text and "25% of the 334" not in text


def test_every_docs_link_of_the_readme_points_to_an_existing_file():
    targets = LINK.findall(README.read_text())
    docs = [t for t in targets if t.startswith("docs/") and t.endswith(".md")]
    assert "docs/results.md" in docs and len(set(docs)) >= 5
    missing = [t for t in targets if not re.match(r"[a-z]+:", t) and not (REPO / t).is_file()]
    assert not missing, f"README.md links to files that do not exist: {missing}"


def test_every_relative_link_of_the_docs_points_to_an_existing_file():
    missing = []
    for doc in sorted((REPO / "docs").glob("*.md")):
        for target in LINK.findall(doc.read_text()):
            if not re.match(r"[a-z]+:", target) and not (doc.parent / target).exists():
                missing.append(f"{doc.name} -> {target}")
    assert not missing, f"docs link to files that do not exist: {missing}"


def test_suggestion_shares_leave_unclear_out():
    df = pd.DataFrame({"model": ["a"] * 5 + ["expert"], "success": [False] * 6,
                       "suggestion_category": ["execution", "semantic", "semantic", "semantic",
                                               "unclear", "execution"]})
    text = suggestion_shares_markdown(df)
    assert "| all | 1 | 3 | 1 | 25% | 75% |" in text  # 1 / (1 + 3), the expert left out
    assert "of the 4 decided policy failures" in text and "1 of 5 are unclear" in text


def test_failure_subtypes_count_each_arm_over_its_seeds_and_leave_the_expert_out():
    df = pd.DataFrame({
        "model": ["a@seed0", "a@seed1", "a@seed1", "b@seed0", "a@seed0", "expert"],
        "success": [False, False, False, False, True, False],
        "suggestion_category": ["semantic", "semantic", None, "execution", "semantic",
                                "semantic"],
        "suggestion_subtype": ["freezing", "freezing", None, "slip", "freezing", "freezing"]})
    rows = {tuple(line.split()) for line in failure_subtypes(df).splitlines()}
    assert ("semantic", "freezing", "2", "0") in rows  # a's two seeds; the success and expert out
    assert ("execution", "slip", "0", "1") in rows and ("unclear", "-", "1", "0") in rows
    assert failure_subtypes(df[df["success"]]) == "No failures."


def test_report_rewrites_only_the_block_of_a_readme(tmp_path):
    from tap_core.cli import main
    from tap_core.errors import ConfigError

    readme = tmp_path / "README.md"
    readme.write_text(f"# Title\n\n{REPORT_BEGIN}\nold numbers\n{REPORT_END}\n\nafter\n")
    assert main(["report", "--readme", str(readme)]) == 0
    text = readme.read_text()
    df = read_results(f"sqlite:///{FIXTURES / 'results.db'}")
    block = report_markdown(df, FIXTURES / "paper", split=default_split(df), fixtures=FIXTURES).strip()
    assert text == f"# Title\n\n{REPORT_BEGIN}\n{block}\n{REPORT_END}\n\nafter\n"
    readme.write_text("no markers here")
    with pytest.raises(ConfigError, match="must hold"):
        replace_report_block("no markers here", "x")
    assert main(["report", "--readme", str(readme)]) == 2
    assert readme.read_text() == "no markers here"  # a refused write changes nothing


def test_report_rewrites_the_block_of_every_file_given_or_of_none(tmp_path):
    from tap_core.cli import main

    readme, results = tmp_path / "README.md", tmp_path / "results.md"
    for path in (readme, results):
        path.write_text(f"# {path.stem}\n\n{REPORT_BEGIN}\nold numbers\n{REPORT_END}\n")
    assert main(["report", "--readme", str(readme), str(results)]) == 0
    block = fixture_block()
    for path in (readme, results):
        assert path.read_text() == f"# {path.stem}\n\n{REPORT_BEGIN}\n{block}\n{REPORT_END}\n"
    stale = f"# README\n\n{REPORT_BEGIN}\nold numbers\n{REPORT_END}\n"
    readme.write_text(stale)
    results.write_text("no markers here")
    assert main(["report", "--readme", str(readme), str(results)]) == 2
    assert readme.read_text() == stale  # the refused second file stopped the first's write too
    assert main(["report", "--readme", str(readme), str(tmp_path / "none.md")]) == 2
    assert readme.read_text() == stale


def test_report_rewrites_the_seeds_table_where_a_file_holds_it(tmp_path):
    from tap_core.cli import main

    readme = tmp_path / "README.md"
    readme.write_text(f"# R\n\n{SEEDS_BEGIN}\nold\n{SEEDS_END}\n")
    assert main(["report", "--readme", str(readme)]) == 0
    table = seeds_block(FIXTURES / "comparisons").strip()
    assert readme.read_text() == f"# R\n\n{SEEDS_BEGIN}\n{table}\n{SEEDS_END}\n"
    # a file with both blocks gets both; one with neither is refused and nothing is written
    both = tmp_path / "results.md"
    both.write_text(f"{SEEDS_BEGIN}\n{SEEDS_END}\n{REPORT_BEGIN}\n{REPORT_END}\n")
    assert main(["report", "--readme", str(both)]) == 0
    assert block_of(both, SEEDS_BEGIN, SEEDS_END) == table
    assert block_of(both) == fixture_block()
    readme.write_text("old")
    assert main(["report", "--readme", str(both), str(readme)]) == 2
    assert readme.read_text() == "old"
