"""`tap report`: our evaluation tables beside the paper's, as Markdown (for the README)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from tap_core.cli._tyro import parse
from tap_core.workspace import FIXTURES


@dataclass
class ReportArgs:
    """Our evaluation tables beside the paper's (Markdown)."""

    store: str = f"sqlite:///{FIXTURES / 'results.db'}"  # SQLAlchemy URL of the results store
    paper: Path = FIXTURES / "paper"  # folder of the paper CSVs
    markdown: bool = False  # print tables.report_markdown(...) (one Markdown document) instead


def run(argv: Sequence[str], prog: str) -> int:
    """Print the report."""
    from tap_core.evaluation import tables
    from tap_core.store import read_results

    args = parse(ReportArgs, argv, prog)
    df = read_results(args.store)
    if args.markdown:
        print(tables.report_markdown(df, args.paper))
        return 0
    print("### Real-world protocol\n\n" + tables.real_world_markdown(df, args.paper))
    print("\n### SIMPLER layout\n\n" + tables.simpler_markdown(df, args.paper))
    print("\n### Automatic failure suggestions (counts)\n\n```\n" + tables.failure_split(df)
          + "\n```")
    return 0
