"""`tap report`: our evaluation tables beside the paper's, as Markdown (for the README)."""

from __future__ import annotations

import argparse
from pathlib import Path

from tap_core.evaluation.tables import failure_split, real_world_markdown, simpler_markdown
from tap_core.store import LabelStore
from tap_core.workspace import FIXTURES


def _cmd(args: argparse.Namespace) -> int:
    df = LabelStore(args.store).results()
    paper = Path(args.paper)
    print("### Real-world protocol\n\n" + real_world_markdown(df, paper))
    print("\n### SIMPLER layout\n\n" + simpler_markdown(df, paper))
    print("\n### Automatic failure suggestions (counts)\n\n```\n" + failure_split(df) + "\n```")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="our evaluation tables beside the paper's (Markdown)")
    p.add_argument("--store", default=f"sqlite:///{FIXTURES / 'results.db'}")
    p.add_argument("--paper", default=str(FIXTURES / "paper"), help="folder of the paper CSVs")
    p.set_defaults(func=_cmd)
