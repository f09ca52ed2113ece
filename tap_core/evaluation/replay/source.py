"""Where a replay's inputs come from: a results-store row resolved to its trace, its
perturbation and its policy, with every stored path kept inside the folders it may come from."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tap_core.data.trace import load_trace
from tap_core.errors import TapError
from tap_core.evaluation.replay.config import NotReplayable
from tap_core.evaluation.rollout import cached_agent
from tap_core.policies.spec import PolicyRef
from tap_core.sim import Perturbation


@dataclass
class ReplaySource:
    """Everything a replay needs, resolved from a results-store row."""

    uid: str
    episode_id: int | None
    task: str
    seed: int
    perturbation: Any  # tap_core.sim.Perturbation
    checkpoint: str | None  # resolved path or spec, "expert", or None when it is missing
    trace: Any  # tap_core.data.trace.Trace
    missing: str = ""  # why the checkpoint is None
    trace_path: Path | None = None  # where the trace was read from


def stored_file(rel: str | None, roots: Sequence[Path]) -> Path | None:
    """The first of `roots` / rel that is a file and lies inside that root once resolved: a
    path from a store or a label file never leaves it."""
    if not rel:
        return None
    path = Path(rel)
    for root in roots:
        top = Path(root).resolve()
        found = (path if path.is_absolute() else top / path).resolve()
        if found.is_relative_to(top) and found.is_file():
            return found
    return None


def resolve_policy(ckpt: str, roots: Sequence[Path], name: str) -> str:
    """The stored policy of an episode with its path found inside one of `roots` (a native
    checkpoint or a `KIND:PATH` spec; a `callable:` spec names a module, kept as it is).
    Raises NotReplayable when it is missing or its path leaves the roots."""
    try:
        return str(PolicyRef.parse(ckpt).resolve(roots))
    except TapError as err:
        raise NotReplayable(f"{name}: its checkpoint {ckpt or '(none)'} is missing from "
                            f"{', '.join(map(str, roots))}") from err


def replay_source(episode: dict[str, Any], roots: Sequence[Path]) -> ReplaySource:
    """The replay inputs of a stored episode; `roots` are the folders its relative paths are
    resolved against (the store's folder, then the workspace). Raises NotReplayable."""
    name = f"episode {episode.get('id', '?')} ({episode.get('uid', '?')})"
    if episode.get("source", "sim") != "sim":
        raise NotReplayable(f"{name} is an imported {episode.get('source')} video with no "
                            "simulator behind it; it is shown at its native resolution")
    pert = (episode.get("extras") or {}).get("perturbation")
    if pert is None or episode.get("seed") is None or not episode.get("task"):
        raise NotReplayable(f"{name} stores no task / seed / perturbation (extras."
                            "perturbation); only evaluation episodes can be replayed")
    trace_path = stored_file(episode.get("trace"), roots)
    if trace_path is None:
        raise NotReplayable(f"{name}: its trace {episode.get('trace') or '(none)'} is missing "
                            f"from {', '.join(map(str, roots))}")
    try:
        trace, perturbation = load_trace(trace_path), Perturbation(**pert)
    except (TapError, TypeError, ValueError) as err:
        raise NotReplayable(f"{name}: {err}") from err
    try:
        ckpt, missing = resolve_policy(episode.get("checkpoint") or "", roots, name), ""
    except NotReplayable as err:
        if trace.states is None:  # without states only the policy or its actions can replay
            raise
        ckpt, missing = None, str(err)
    return ReplaySource(str(episode.get("uid") or ""), episode.get("id"), episode["task"],
                        int(episode["seed"]), perturbation, ckpt, trace, missing, trace_path)


def policy_agent(src: ReplaySource) -> Any:
    """The episode's policy as an agent; ReplayError says why there is none."""
    if src.checkpoint is None:
        raise NotReplayable(src.missing)
    try:
        PolicyRef.parse(src.checkpoint).check_trusted()
        return cached_agent(src.checkpoint)
    except TapError as err:
        raise NotReplayable(f"its policy does not load: {err}") from err


def episode_roots(store: Any) -> list[Path]:
    """Folders a store's relative media paths resolve against (its folder, the workspace)."""
    from tap_core.failures.queue import media_roots  # heavy: pandas, sqlalchemy, matplotlib

    return media_roots(store)
