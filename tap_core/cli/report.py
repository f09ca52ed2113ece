"""`tap report`: our evaluation tables beside the paper's, as Markdown (for the README and
docs/results.md: `tap report --readme README.md docs/results.md` rewrites the block of both).

The tables show one seed split (`--split`; default test when the store has test rows, else
all) and the header says which, so a report never pools splits silently."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import sqlalchemy as sa

from tap_core.cli._tyro import parse
from tap_core.errors import AnalysisError, ConfigError
from tap_core.evaluation.grounding import grounding_markdown, store_grounding
from tap_core.evaluation.protocol import REAL_WORLD_TASKS, SIMPLER_TASKS
from tap_core.evaluation.tables.paper import real_world_markdown, simpler_markdown
from tap_core.evaluation.tables.report import replace_report_block, report_markdown
from tap_core.evaluation.tables.splits import (
    default_split,
    select_split,
    split_caption,
    split_labels,
)
from tap_core.evaluation.tables.suggestions import failure_split, failure_subtypes
from tap_core.scaling import seeds as sd
from tap_core.store import read_results
from tap_core.workspace import FIXTURES


@dataclass
class ReportArgs:
    """Our evaluation tables beside the paper's (Markdown)."""

    store: str = f"sqlite:///{FIXTURES / 'results.db'}"  # SQLAlchemy URL of the results store
    paper: Path = FIXTURES / "paper"  # folder of the paper CSVs
    markdown: bool = False  # print tables.report_markdown(...) (one Markdown document) instead
    readme: list[Path] = field(default_factory=list)
    """write the Markdown report between the report markers of each of these files (e.g.
    README.md docs/results.md); every file is checked before any is written"""
    seed_runs: Path | None = None
    """print, instead, the curve over demos of the training-seed runs in this comparisons/
    folder (e.g. fixtures/comparisons): each arm's across-seed five-scenario average"""
    split: Literal["test", "val", "unsplit", "all"] | None = None
    """seed split to show: test | val | unsplit (no split recorded) | all (pooled); default
    test if the store has test rows, else all"""


def run(argv: Sequence[str], prog: str) -> int:
    """Print the report."""
    args = parse(ReportArgs, argv, prog)
    if args.seed_runs is not None:
        return _seed_runs(args.seed_runs)
    df = read_results(args.store)
    split = args.split or default_split(df)
    shown = select_split(df, split)
    if shown.empty:
        held = sorted(set(split_labels(df))) or ["none"]
        raise ConfigError(f"the store {args.store} has no {split!r} rows (it holds: "
                          f"{', '.join(held)}); pick --split from those")
    if args.markdown or args.readme:
        block = report_markdown(df, args.paper, split,
                                FIXTURES if _is_fixture_store(args.store) else None)
        if not args.readme:
            print(block)
            return 0
        rewritten = {}
        for path in args.readme:  # all checked first, so a refused file leaves every one as it was
            if not path.is_file():
                raise ConfigError(f"--readme {path}: no such file")
            try:
                rewritten[path] = replace_report_block(path.read_text(), block)
            except ConfigError as err:
                raise ConfigError(f"--readme {path}: {err}") from err
        for path, text in rewritten.items():
            path.write_text(text)
            print(f"[report] results block of {path} rewritten")
        return 0
    print(split_caption(df, split) + "\n")
    if shown["task"].isin(REAL_WORLD_TASKS).any():
        print("### Real-world protocol\n\n" + real_world_markdown(shown, args.paper))
    if shown["task"].isin(SIMPLER_TASKS).any():
        print("\n### SIMPLER layout\n\n" + simpler_markdown(shown, args.paper))
    grounding = store_grounding(args.store, shown)
    if not grounding.empty:
        print("\n### Grounding: the shared table, where only the instruction names the target"
              "\n\n" + grounding_markdown(grounding))
    print("\n### Automatic failure suggestions (counts)\n\n```\n" + failure_split(shown)
          + "\n```\n\nBy subtype, each arm's training seeds together:\n\n```\n"
          + failure_subtypes(shown) + "\n```")
    return 0


def _seed_runs(folder: Path) -> int:
    """The runs `seeds.find_runs` finds in `folder`, then their curve over demos."""
    runs = sd.find_runs(folder)
    if not runs:
        raise ConfigError(f"--seed-runs {folder}: no {sd.RUNS_DIR}/<run>/{sd.FILE} there")
    for run in runs:
        try:
            print(f"- {sd.run_label(run)}: {sd.describe_run(run / sd.RUN_FILE)}")
        except AnalysisError as err:
            print(f"- {run.name}: {err}")
    curve = sd.demo_curve(runs)
    print("\nFive-scenario average, success % over training seeds (95% over seeds, then "
          "trials; each seed's value in brackets):\n\n" + sd.curve_markdown(curve) + "\n")
    print("\n".join(f"- {line}" for line in sd.describe_curve(curve)))
    return 0


def _is_fixture_store(url: str) -> bool:
    """Whether `url` is the fixtures' results store, whose checkpoints and size the report's
    headline describes (another store's run has checkpoints of its own)."""
    parsed = sa.make_url(url)
    return parsed.get_backend_name() == "sqlite" and bool(parsed.database) and Path(
        parsed.database).resolve() == (FIXTURES / "results.db").resolve()
