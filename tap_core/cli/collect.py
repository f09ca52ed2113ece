"""`tap collect play|expert`: random play (Algorithm 1) and scripted expert demos."""

from __future__ import annotations

import argparse
from pathlib import Path

from tap_core.data.collect import _shutdown_pools, collect_expert, collect_play
from tap_core.errors import DataError


def _cmd_play(args: argparse.Namespace) -> int:
    from tap_core.data.play import PlayConfig

    overrides = {"reset_every": args.reset_every} if args.reset_every else {}
    cfg = PlayConfig(**overrides)
    out = Path(args.out)
    summary = collect_play(args.hours, out, args.workers, args.seed, cfg)
    print(
        f"play: {summary['episodes_written']} episodes written, "
        f"{summary['episodes_skipped_existing']} already on disk, of {summary['episodes_total']}"
        f" ({summary['robot_seconds_simulated'] / 3600:.3f} robot-hours simulated in "
        f"{summary['wall_seconds']:.1f} s) under {out}"
    )
    if summary["robot_seconds_simulated"] > 0:
        print(
            f"play: contact in {100 * summary['contact_share']:.1f}% of 5 Hz steps "
            f"(both fingers: {100 * summary['grasp_share']:.1f}%), "
            f"{summary['objects_moved_per_episode']:.2f} objects moved per episode"
        )
    return 0


def _cmd_expert(args: argparse.Namespace) -> int:
    out = Path(args.out)
    try:
        s = collect_expert(args.task, args.episodes, out, args.workers, args.scenario, args.seed,
                           args.noise, args.source, args.keep_failed, args.max_attempts)
    finally:
        _shutdown_pools()
    print(
        f"expert {args.task} ({args.scenario}): {s['written']} episodes written, "
        f"{s['existing']} already on disk; {s['failed']} of {s['attempted']} attempts failed"
        + (" (kept)" if args.keep_failed else " (not stored)")
        + (f", {s['failed_earlier']} failed in earlier runs (skipped)" if s["failed_earlier"]
           else "")
        + f"; {s['kept']}/{s['target']} under {out}"
    )
    if s["kept"] < s["target"]:
        raise DataError(
            f"only {s['kept']} of {s['target']} successful episodes in {s['attempted'] + s['existing'] + s['failed_earlier']}"
            f" attempts; raise --max-attempts or check the expert for task {args.task!r}"
        )
    return 0


# ---------------------------------------------------------------- CLI
def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register `tap collect play` and `tap collect expert`."""
    p = sub.add_parser("collect", help="generate random play or expert episodes")
    kinds = p.add_subparsers(dest="kind", required=True)

    pp = kinds.add_parser("play", help="random play (Algorithm 1), 25 Hz executed, 5 Hz stored")
    pp.add_argument("--hours", type=float, required=True, help="robot-hours of play to generate")
    pp.add_argument("--out", required=True, help="dataset root (episodes go to OUT/episodes)")
    pp.add_argument("--workers", type=int, default=1, help="worker processes")
    pp.add_argument("--seed", type=int, default=0, help="seed of the whole run")
    pp.add_argument("--reset-every", type=int, default=0,
                    help="episodes between object resets (default PlayConfig: 30 min)")
    pp.set_defaults(func=_cmd_play)

    pe = kinds.add_parser("expert", help="scripted-expert demonstrations of one task")
    pe.add_argument("--task", required=True, help="task name (tap_core.sim.TASKS)")
    pe.add_argument("--episodes", type=int, required=True, help="successful episodes wanted")
    pe.add_argument("--out", required=True, help="dataset root (episodes go to OUT/episodes)")
    pe.add_argument("--scenario", default="standard", help="perturbation preset (SCENARIOS)")
    pe.add_argument("--seed", type=int, default=0, help="seed of the whole run")
    pe.add_argument("--noise", type=float, default=0.0, help="human-like noise of the expert")
    pe.add_argument("--source", default="expert", choices=["expert", "other_task"],
                    help="other_task: task-irrelevant demos, stored without instruction")
    pe.add_argument("--workers", type=int, default=1, help="worker processes")
    pe.add_argument("--keep-failed", action="store_true", help="store failed attempts too")
    pe.add_argument("--max-attempts", type=int, default=None,
                    help="give up after this many attempts (default 3 N + 10)")
    pe.set_defaults(func=_cmd_expert)
