"""`tap labels import|export|stats|verify`: move failure labels and failure videos in and out of
the label store, print the execution vs semantic split with inter-annotator agreement, and check
the label log's hash chain. Import and export act as `TAP_USER` (default the login name) in the
role the workspace's roles.json gives it (tap_core.identity)."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from tap_core.cli._tyro import parse_subcommand
from tap_core.errors import LabelStoreError
from tap_core.failures.label_export import export_csv, export_json
from tap_core.failures.label_import import import_labels
from tap_core.failures.video_import import import_videos
from tap_core.identity import cli_actor, require
from tap_core.store import LabelStore
from tap_core.workspace import workspace_dir

STORE_HELP = "SQLAlchemy URL of the store (default: the workspace's results.db)"


@dataclass
class ImportArgs:
    """Merge a label file (JSON/CSV) or a folder of MP4s."""

    path: tyro.conf.Positional[Path]  # exported .json/.csv, or a folder of MP4 videos
    metadata: Path | None = None  # CSV with a 'file' column
    store: Annotated[str | None, tyro.conf.arg(help=STORE_HELP)] = None

    def run(self) -> int:
        return run_import(self)


@dataclass
class ExportArgs:
    """Write labels as JSON (lossless, every episode) or CSV (the labelled episodes)."""

    format: Literal["json", "csv"] = "json"  # file format
    out: Path | None = None  # file to write (default: stdout)
    all: bool = False  # CSV: every episode of the store, not only the labelled ones
    store: Annotated[str | None, tyro.conf.arg(help=STORE_HELP)] = None

    def run(self) -> int:
        return run_export(self)


@dataclass
class StatsArgs:
    """Counts, execution/semantic shares, agreement."""

    store: Annotated[str | None, tyro.conf.arg(help=STORE_HELP)] = None
    json: bool = False  # print JSON instead of tables

    def run(self) -> int:
        return run_stats(self)


@dataclass
class VerifyArgs:
    """Check the label log's hash chain: edited, deleted or reordered records are named."""

    store: Annotated[str | None, tyro.conf.arg(help=STORE_HELP)] = None

    def run(self) -> int:
        verdict = _store(self.store).verify()
        print(verdict)
        return 0 if verdict.holds else 1


def run(argv: Sequence[str], prog: str) -> int:
    """`tap labels import|export|stats|verify ...`."""
    commands = {"import": ImportArgs, "export": ExportArgs, "stats": StatsArgs,
                "verify": VerifyArgs}
    return parse_subcommand(commands, argv, prog).run()


def _store(url: str | None) -> LabelStore:
    return LabelStore(url)


def run_import(args: ImportArgs) -> int:
    """Merge a label file, or import a folder of failure videos."""
    actor = cli_actor(workspace_dir())
    require(actor, "import")
    store = _store(args.store)
    if args.path.is_dir():
        root = workspace_dir()
        report = import_videos(
            store, args.path, root / "imported_videos", args.metadata, media_root=root
        )
        for name, ep_id in report.imported:
            print(f"imported {name} -> episode {ep_id}")
        for name, reason in report.skipped:
            print(f"skipped {name}: {reason}")
        print(f"{len(report.imported)} imported, {len(report.skipped)} skipped")
        return 0
    if not args.path.is_file():
        raise LabelStoreError(f"{args.path} is neither a label file nor a folder of videos")
    kind = "csv" if args.path.suffix.lower() == ".csv" else "json"
    rep = import_labels(store, args.path.read_bytes(), kind, name=args.path.name,
                                  imported_by=actor.name)
    print(
        f"episodes: {rep.episodes_added} added, {rep.episodes_matched} matched; "
        f"labels: {rep.labels_added} added, {rep.labels_skipped} already present"
    )
    return 0


def run_export(args: ExportArgs) -> int:
    """Write the store's labels as JSON or CSV."""
    require(cli_actor(workspace_dir()), "export")
    store = _store(args.store)
    text = (export_json(store) if args.format == "json"
            else export_csv(store, labelled_only=not args.all))
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
        print(f"wrote {args.out}")
    return 0


def stats(store) -> dict:
    """Counts, shares per model and scenario, and agreement, as plain data."""
    from tap_core.failures import agreement as ag  # heavy: matplotlib, pandas (stats only)

    table = ag.current_table(store)
    ref = ag.reference_labels(table)
    inter = ag.agreement(table)
    sugg = ag.suggestion_agreement(store)
    return {
        "counts": store.counts(),
        "shares": ag.shares(ref).to_dict(orient="records"),
        "overall": ag.shares(ref.assign(all="all"), by=("all",)).to_dict(orient="records"),
        "agreement": {
            "method": inter.method,
            "kappa": inter.kappa,
            "n": inter.n_episodes,
            "annotators": inter.annotators,
            "reason": inter.reason,
        },
        "suggestion_kappa": {"kappa": sugg.kappa, "n": sugg.n_episodes, "reason": sugg.reason},
        "disagreements": int(len(ag.disagreements(table))),
        "annotators": ag.annotator_quality(table).to_dict(orient="records"),
    }


def run_stats(args: StatsArgs) -> int:
    """Print counts, the execution/semantic split and agreement."""
    result = stats(_store(args.store))
    if args.json:
        print(json.dumps(result, indent=1, default=str))
        return 0
    c = result["counts"]
    print(
        f"episodes {c['episodes']}  failures {c['failures']}  "
        f"labelled {c['labelled_episodes']}  label rows {c['label_rows']}"
    )
    print("model / scenario: execution semantic unclear (execution share)")
    for r in result["shares"] + result["overall"]:
        group = " / ".join(str(r[k]) for k in ("model", "scenario") if k in r) or r.get("all")
        share = r["execution_share"]
        share_text = "-" if share != share else f"{share:.0%}"  # NaN when nothing decided
        print(f"  {group}: {r['execution']} {r['semantic']} {r['unclear']} ({share_text})")
    print("  paper: 25% execution, 75% semantic")
    a = result["agreement"]
    kappa = "n/a" if a["kappa"] is None else f"{a['kappa']:.3f}"
    print(f"agreement ({a['method'] or '-'}, {a['n']} episodes): {kappa} {a['reason']}")
    s = result["suggestion_kappa"]
    kappa = "n/a" if s["kappa"] is None else f"{s['kappa']:.3f}"
    print(f"suggestion vs human (Cohen, {s['n']} episodes): {kappa} {s['reason']}")
    print(f"disagreements to adjudicate: {result['disagreements']}")
    for q in result["annotators"]:
        gold = ("no gold episode labelled" if not q["gold_n"] else
                f"gold {q['gold_correct']}/{q['gold_n']} [{q['gold_lo']:.0%}, {q['gold_hi']:.0%}]")
        kappa = ("kappa n/a" if q["kappa"] != q["kappa"] else
                 f"kappa vs the others {q['kappa']:.2f} [{q['kappa_lo']:.2f}, {q['kappa_hi']:.2f}]"
                 f" over {q['kappa_n']} episodes")
        print(f"  {q['annotator']}: {gold}; {kappa}")
    return 0
