"""`tap report`: our evaluation tables beside the paper's, as Markdown (for the README and
docs/results.md: `tap report --readme README.md docs/results.md` rewrites the generated blocks
each holds: the one-run report, and the table over training seeds from `--seed-runs`, by
default fixtures/comparisons).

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
from tap_core.evaluation.tables.report import (
    REPORT_BEGIN,
    REPORT_END,
    SEEDS_BEGIN,
    SEEDS_END,
    replace_report_block,
    report_markdown,
)
from tap_core.evaluation.tables.splits import (
    default_split,
    select_split,
    split_caption,
    split_labels,
)
from tap_core.evaluation.tables.suggestions import failure_split, failure_subtypes
from tap_core.scaling import seed_files
from tap_core.scaling.demo_curve import curve_markdown, demo_curve, describe_curve, regime_markdown
from tap_core.store import read_results
from tap_core.workspace import FIXTURES


@dataclass
class ReportArgs:
    """Our evaluation tables beside the paper's (Markdown)."""

    store: str = f"sqlite:///{FIXTURES / 'results.db'}"  # SQLAlchemy URL of the results store
    paper: Path = FIXTURES / "paper"  # folder of the paper CSVs
    markdown: bool = False  # print tables.report_markdown(...) (one Markdown document) instead
    readme: list[Path] = field(default_factory=list)
    """rewrite the generated blocks each of these files holds (e.g. README.md
    docs/results.md): the report, and the table over training seeds; every file is checked
    before any is written"""
    seed_runs: Path | None = None
    """print, instead, the curve over demos of the training-seed runs in this comparisons/
    folder (e.g. fixtures/comparisons): each arm's across-seed five-scenario average; with
    --readme, where the seeds table comes from (default fixtures/comparisons)"""
    split: Literal["test", "val", "unsplit", "all"] | None = None
    """seed split to show: test | val | unsplit (no split recorded) | all (pooled); default
    test if the store has test rows, else all"""


def run(argv: Sequence[str], prog: str) -> int:
    """Print the report."""
    args = parse(ReportArgs, argv, prog)
    if args.seed_runs is not None and not args.readme:
        return _seed_runs(args.seed_runs)
    df = read_results(args.store)
    split = args.split or default_split(df)
    shown = select_split(df, split)
    if shown.empty:
        held = sorted(set(split_labels(df))) or ["none"]
        raise ConfigError(f"the store {args.store} has no {split!r} rows (it holds: "
                          f"{', '.join(held)}); pick --split from those")
    if args.readme:
        return _rewrite(args, df, split)
    if args.markdown:
        print(report_markdown(df, args.paper, split,
                              FIXTURES if _is_fixture_store(args.store) else None))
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


def seeds_block(folder: Path) -> str:
    """The README's table over training seeds: `demo_curve.regime_markdown` of the runs in
    `folder` (a comparisons/ folder)."""
    runs = seed_files.find_runs(folder)
    if not runs:
        raise ConfigError(f"{folder}: no {seed_files.RUNS_DIR}/<run>/{seed_files.FILE} there")
    return regime_markdown(demo_curve(runs))


def _rewrite(args: ReportArgs, df, split: str) -> int:
    """Each --readme file with the blocks it holds rewritten; all checked before any write."""
    makers = {(REPORT_BEGIN, REPORT_END): lambda: report_markdown(
                  df, args.paper, split, FIXTURES if _is_fixture_store(args.store) else None),
              (SEEDS_BEGIN, SEEDS_END): lambda: seeds_block(
                  args.seed_runs or FIXTURES / "comparisons")}
    blocks: dict[tuple[str, str], str] = {}
    rewritten = {}
    for path in args.readme:
        if not path.is_file():
            raise ConfigError(f"--readme {path}: no such file")
        text = path.read_text()
        held = [markers for markers in makers if markers[0] in text]
        if not held:
            raise ConfigError(f"--readme {path}: it holds neither {REPORT_BEGIN} nor "
                              f"{SEEDS_BEGIN}")
        for markers in held:
            if markers not in blocks:
                blocks[markers] = makers[markers]()
            try:
                text = replace_report_block(text, blocks[markers], *markers)
            except ConfigError as err:
                raise ConfigError(f"--readme {path}: {err}") from err
        rewritten[path] = text
    for path, text in rewritten.items():
        path.write_text(text)
        print(f"[report] generated blocks of {path} rewritten")
    return 0


def _seed_runs(folder: Path) -> int:
    """The runs `seeds.find_runs` finds in `folder`, then their curve over demos."""
    runs = seed_files.find_runs(folder)
    if not runs:
        raise ConfigError(f"--seed-runs {folder}: no {seed_files.RUNS_DIR}/<run>/{seed_files.FILE} there")
    for run in runs:
        try:
            print(f"- {seed_files.run_label(run)}: {seed_files.describe_run(run / seed_files.RUN_FILE)}")
        except AnalysisError as err:
            print(f"- {run.name}: {err}")
    curve = demo_curve(runs)
    print("\nFive-scenario average, success % over training seeds (95% over seeds, then "
          "trials; each seed's value in brackets):\n\n" + curve_markdown(curve) + "\n")
    print("\n".join(f"- {line}" for line in describe_curve(curve)))
    return 0


def _is_fixture_store(url: str) -> bool:
    """Whether `url` is the fixtures' results store, whose checkpoints and size the report's
    headline describes (another store's run has checkpoints of its own)."""
    parsed = sa.make_url(url)
    return parsed.get_backend_name() == "sqlite" and bool(parsed.database) and Path(
        parsed.database).resolve() == (FIXTURES / "results.db").resolve()
