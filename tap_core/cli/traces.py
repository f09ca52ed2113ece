"""`tap traces`: give a store's traces the physics state of every step (trace version 3), so
that their replays restore and render instead of simulating again. Each older trace's stored
actions are driven again from its seed through the evaluation's rollout, which records the new
trace (positions and states from one run, so they agree). Where today's physics then ends the
episode otherwise than the store holds, its policy runs it again closed loop; if that ends
otherwise too, the old trace stays and the episode is named; with --reevaluate such an episode
is evaluated again instead (its job: the same seed, scene and checkpoint) and the store holds
today's outcome, with the old one under extras `rerecorded`. How far the new positions lie
from the old ones is reported."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated

import numpy as np
import tyro
from tqdm import tqdm

from tap_core.cli._tyro import parse
from tap_core.data.trace import save_trace
from tap_core.errors import TapError
from tap_core.evaluation.protocol import Job
from tap_core.evaluation.replay.simulation import with_states
from tap_core.evaluation.replay.source import episode_roots, replay_source
from tap_core.evaluation.rollout import run_job
from tap_core.evaluation.runner import eval_folder
from tap_core.store import LabelStore
from tap_core.workspace import default_db_url


@dataclass
class TracesArgs:
    """Add the physics state of every step to a store's older traces."""

    store: Annotated[str | None, tyro.conf.arg(
        help="SQLAlchemy URL of the store (default: the workspace's results.db)")] = None
    dry_run: bool = False  # check every trace, write none
    reevaluate: bool = False
    """evaluate again (same job) an episode today's physics ends otherwise both ways, and store
    today's outcome, trace and video; refused for a labelled episode"""


def run(argv: Sequence[str], prog: str) -> int:
    """Upgrade each trace without states; print what was kept and why."""
    args = parse(TracesArgs, argv, prog)
    store = LabelStore(args.store or default_db_url())
    if store.read_only and not args.dry_run:
        store.close()
        raise TapError(f"{args.store or default_db_url()} opens read-only (the committed "
                       "fixtures do): run on a copy of its folder, then copy it back")
    try:
        _upgrade(args, store)
    finally:
        store.close()
    return 0


def _upgrade(args: TracesArgs, store) -> None:
    rows = store.results()
    rows = rows[rows["trace"].notna() & (rows["source"] == "sim")]
    episodes = [store.episode(int(i)) for i in rows["id"]]
    roots = episode_roots(store)
    done, kept, drift, closed, synced, rerun = 0, [], [], [], 0, []
    for ep in tqdm(episodes, desc="traces", unit="episode"):
        try:
            src = replay_source(ep, roots)
            if src.trace.states is not None:  # the store's final poses follow its trace
                synced += _sync_final_poses(store, args.dry_run, ep, src.trace)
                continue
            stored = (bool(ep["success"]), bool(ep["partial"]))
            trace, deviation, *outcome = with_states(src)
            if tuple(outcome) != stored:  # today's physics parts ways: the policy, run again
                closed.append(int(ep["id"]))
                trace, deviation, *outcome = with_states(src, closed_loop=True)
            if tuple(outcome) != stored:
                why = (f"driven again, and run again closed loop, it ends success={outcome[0]} "
                       f"partial={outcome[1]}; the store holds success={stored[0]} "
                       f"partial={stored[1]}")
                if not args.reevaluate:
                    raise TapError(why)
                if not args.dry_run:
                    rerun.append(_reevaluate(store, ep, src, why))
                continue
        except TapError as err:
            kept.append(f"episode {ep['id']}: {err}")
            continue
        drift.append(deviation)
        if not args.dry_run:
            save_trace(trace, src.trace_path)
            _sync_final_poses(store, args.dry_run, ep, trace)
        done += 1
    verb = "would add" if args.dry_run else "added"
    print(f"{verb} states to {done} traces; {len(kept)} kept as they were")
    if drift:
        mm = 1e3 * np.array(drift)
        print(f"new positions against the old: median {np.median(mm):.3g} mm, "
              f"{(mm < 1).sum()} under 1 mm, {(mm >= 10).sum()} from 1 cm, max {mm.max():.3g} mm")
    if synced:
        print(f"{synced} stored final poses set to their trace's")
    if closed:
        print(f"{len(closed)} ended otherwise from their stored actions and were run again "
              f"closed loop with their policy: episodes {', '.join(map(str, closed))}")
    for line in kept:
        print(f"  {line}")
    if rerun:
        print(f"{len(rerun)} evaluated again, today's outcome stored:")
        for line in rerun:
            print(f"  {line}")


def _reevaluate(store, ep: dict, src, why: str) -> str:
    """Run the episode's job again (seed, scene, checkpoint) and store its new recording in
    place of the old (LabelStore.rerecord), the old outcome under extras `rerecorded`."""
    if src.checkpoint is None:
        raise TapError(f"its policy is missing ({src.missing})")
    job = Job(model=ep["model"], checkpoint=src.checkpoint, task=ep["task"],
              scenario=ep["scenario"], trial=int(ep["trial"]), seed=int(ep["seed"]),
              perturbation=ep["extras"].get("perturbation", {}), uid=ep["uid"])
    out = eval_folder(store.url)
    row = run_job(job, str(out), "failures")
    was = {"success": bool(ep["success"]), "partial": bool(ep["partial"])}
    store.rerecord(int(ep["id"]), **{k: row[k] for k in ("success", "partial", "steps", "video",
                                                           "trace", "suggestion")},
                   extras={**row["extras"], "rerecorded": {"was": was, "why": why}})
    if ep["video"] and ep["video"] != row["video"]:
        (out.parent / ep["video"]).unlink(missing_ok=True)
    return (f"episode {ep['id']}: was success={was['success']} partial={was['partial']}, "
            f"now success={row['success']} partial={row['partial']}")


def _sync_final_poses(store, dry_run: bool, ep: dict, trace) -> int:
    """Set the episode's stored final poses to its trace's last positions (as `rollout`
    rounds them) where they differ; 1 if it changed."""
    poses = {k: np.round(v[-1], 4).tolist() for k, v in trace.object_pos.items()}
    if ep["extras"].get("final_poses") == poses:
        return 0
    if not dry_run:
        store.update_extras(int(ep["id"]), final_poses=poses)
    return 1
