"""Failure suggestions from the simulator's state: the workbench knows what the robot touched,
so a failed rollout's trace often says which failure it was. A suggestion is shown pre-selected
with its evidence; it is never stored as a human label.

Rules, first match wins: a non-target object grasped or moved (semantic / wrong object); the
target grasped and then lost (execution / dropped in transport or slip); the gripper closed
near the target without a grasp (execution / poor contact, depth misjudgement or pre-grasp
misalignment); the target moved away from its goal (semantic / wrong direction); the EE stopped
(semantic / freezing) or kept revisiting the same poses (semantic / repetitive looping); the
target never approached (semantic / instruction ignored); otherwise unclear."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from tap_core.data.trace import Trace
from tap_core.errors import AnalysisError


@dataclass(frozen=True)
class Suggestion:
    """A suggested (category, subtype) with the evidence that triggered it."""

    category: str
    subtype: str | None
    evidence: str
    onset_frame: int | None = None

    def to_dict(self) -> dict:
        """JSON-able dict, the form stored with the episode."""
        return asdict(self)


@dataclass
class SuggestConfig:
    """Thresholds of the suggestion rules (SIMPLER's 3 cm "moved" rule where it applies)."""

    near_m: float = 0.02  # gripper this close (3-D) to an object counts as "reached it"
    moved_m: float = 0.03  # an object displaced more than this has been "moved"
    depth_m: float = 0.015  # EE this far above the object's centre when closing: depth error
    hold_steps: int = 3  # a grasp held this many steps before it was lost is "transport"
    lift_m: float = 0.02  # object lifted this much while held: it was being transported
    still_m: float = 0.002  # EE moving less than this per step counts as still
    freeze_frac: float = 0.4  # trailing share of the episode the EE is still: freezing
    loop_voxel_m: float = 0.03  # voxel size used to detect revisits
    loop_visits: int = 3  # entering the same voxel this many separate times: looping
    ignore_m: float = 0.06  # never closer than this to the target: instruction ignored

    def __post_init__(self) -> None:
        for name in (
            "near_m",
            "moved_m",
            "depth_m",
            "lift_m",
            "still_m",
            "loop_voxel_m",
            "ignore_m",
        ):
            if getattr(self, name) <= 0:
                raise AnalysisError(f"SuggestConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.freeze_frac <= 1:
            raise AnalysisError(
                f"SuggestConfig.freeze_frac must lie in (0, 1], got {self.freeze_frac}"
            )
        if self.hold_steps < 1 or self.loop_visits < 2:
            raise AnalysisError("SuggestConfig hold_steps must be >= 1 and loop_visits >= 2")


def suggest(trace: Trace, config: SuggestConfig | None = None) -> Suggestion:
    """The suggested failure type of a failed rollout, with its evidence."""
    cfg = config or SuggestConfig()
    targets = trace.objects("target")
    for rule in (
        _wrong_object,
        _lost_grasp,
        _closed_on_nothing,
        _wrong_direction,
        _freezing,
        _looping,
    ):
        found = rule(trace, targets, cfg)
        if found is not None:
            return found
    return _ignored_or_unclear(trace, targets, cfg)


def _grasped(trace: Trace, name: str) -> np.ndarray:
    contacts = trace.finger_contacts.get(name)
    if contacts is None:
        return np.zeros(trace.num_steps + 1, dtype=bool)
    return contacts.all(axis=1)


def _displacement(trace: Trace, name: str) -> np.ndarray:
    pos = trace.object_pos[name]
    return np.linalg.norm(pos - pos[0], axis=1)


def _close_onsets(trace: Trace) -> np.ndarray:
    """Frames at which the gripper starts to close (from the measured opening; from the
    command when the opening never changes)."""
    g = trace.gripper_opening
    if float(g.max() - g.min()) >= 1e-4:
        closing = np.diff(g) < -0.1 * float(g.max() - g.min())
    else:
        cmd = trace.gripper_cmd
        span = float(cmd.max() - cmd.min()) if cmd.size else 0.0
        closing = np.diff(np.concatenate([cmd[:1], cmd])) < -0.5 * span if span else cmd < -np.inf
    starts = closing & ~np.concatenate([[False], closing[:-1]])
    return np.flatnonzero(starts)


def _dist(trace: Trace, name: str) -> np.ndarray:
    return np.linalg.norm(trace.ee_pos - trace.object_pos[name], axis=1)


def _wrong_object(trace: Trace, targets: list[str], cfg: SuggestConfig) -> Suggestion | None:
    target_move = max((float(_displacement(trace, n).max()) for n in targets), default=0.0)
    for name in trace.objects("distractor") + trace.objects("other"):
        role = trace.roles[name]
        held = np.flatnonzero(_grasped(trace, name))
        if held.size:
            i = int(held[0])
            return Suggestion(
                "semantic",
                "wrong_object",
                f"fingers closed on the {name} ({role}) at {trace.t[i]:.1f} s",
                i,
            )
        moved = _displacement(trace, name)
        if moved.max() > cfg.moved_m and moved.max() > target_move:
            i = int(np.argmax(moved > cfg.moved_m))
            return Suggestion(
                "semantic",
                "wrong_object",
                f"moved the {name} ({role}) {moved.max() * 100:.1f} cm, more than "
                f"the target ({target_move * 100:.1f} cm), from {trace.t[i]:.1f} s",
                i,
            )
    return None


def _lost_grasp(trace: Trace, targets: list[str], cfg: SuggestConfig) -> Suggestion | None:
    for name in targets:
        held = _grasped(trace, name)
        if not held.any() or held[-1]:
            continue
        start = int(np.argmax(held))
        end = start + int(np.argmax(~held[start:]))  # first frame the grasp is gone
        z = trace.object_pos[name][:, 2]
        lifted = float(z[start:end].max() - z[start])
        if end - start >= cfg.hold_steps and lifted > cfg.lift_m:
            return Suggestion(
                "execution",
                "dropped_in_transport",
                f"held the {name} {end - start} steps and lifted it "
                f"{lifted * 100:.1f} cm, lost it at {trace.t[end]:.1f} s",
                end,
            )
        return Suggestion(
            "execution",
            "slip",
            f"grasped the {name} at {trace.t[start]:.1f} s, it slipped out at {trace.t[end]:.1f} s",
            end,
        )
    return None


def _closed_on_nothing(trace: Trace, targets: list[str], cfg: SuggestConfig) -> Suggestion | None:
    onsets = _close_onsets(trace)
    for name in targets:
        if _grasped(trace, name).any():
            continue
        dist = _dist(trace, name)
        near = [int(k) for k in onsets if dist[k] < cfg.near_m * 2.5]
        if not near:
            continue
        i = near[0]
        d = float(dist[i]) * 100
        contacts = trace.finger_contacts.get(name)
        if contacts is not None and contacts[i:].any():
            return Suggestion(
                "execution",
                "poor_contact",
                f"gripper within {d:.1f} cm of the {name} at {trace.t[i]:.1f} s, "
                "only one finger touched it",
                i,
            )
        dz = float(trace.ee_pos[i, 2] - trace.object_pos[name][i, 2])
        subtype = "depth_misjudgement" if abs(dz) > cfg.depth_m else "pre_grasp_misalignment"
        detail = f", {dz * 100:+.1f} cm in height" if subtype == "depth_misjudgement" else ""
        return Suggestion(
            "execution",
            subtype,
            f"gripper within {d:.1f} cm of the {name} at {trace.t[i]:.1f} s"
            f"{detail}, fingers closed on nothing",
            i,
        )
    return None


def _wrong_direction(trace: Trace, targets: list[str], cfg: SuggestConfig) -> Suggestion | None:
    goal = _goal_direction(trace)
    for name in targets:
        pos = trace.object_pos[name]
        moved = _displacement(trace, name)
        if moved.max() <= cfg.moved_m:
            continue
        i = int(np.argmax(moved > cfg.moved_m))
        delta = pos[-1, :2] - pos[0, :2]
        if goal is not None:
            if float(delta @ goal) < 0:
                return Suggestion(
                    "semantic",
                    "wrong_direction",
                    f"moved the {name} {np.linalg.norm(delta) * 100:.1f} cm "
                    "against the instructed direction",
                    i,
                )
            continue
        for other in trace.objects("other"):
            before = np.linalg.norm(pos[0, :2] - trace.object_pos[other][0, :2])
            after = np.linalg.norm(pos[-1, :2] - trace.object_pos[other][-1, :2])
            if after > before + cfg.moved_m / 2:
                return Suggestion(
                    "semantic",
                    "wrong_direction",
                    f"moved the {name} away from the {other}: "
                    f"{before * 100:.1f} -> {after * 100:.1f} cm",
                    i,
                )
    return None


def _goal_direction(trace: Trace) -> np.ndarray | None:
    """Instructed push direction in the robot base frame (x forward, y left), if any."""
    words = trace.instruction.lower().split()
    for word, vec in (
        ("left", (0.0, 1.0)),
        ("right", (0.0, -1.0)),
        ("forward", (1.0, 0.0)),
        ("backward", (-1.0, 0.0)),
    ):
        if word in words:
            return np.array(vec)
    return None


def _freezing(trace: Trace, _targets: list[str], cfg: SuggestConfig) -> Suggestion | None:
    step = np.linalg.norm(np.diff(trace.ee_pos, axis=0), axis=1)
    if step.size < 4:
        return None
    moving = np.flatnonzero(step >= cfg.still_m)
    last_move = int(moving[-1]) + 1 if moving.size else 0
    still = step.size - last_move
    if still >= cfg.freeze_frac * step.size:
        return Suggestion(
            "semantic",
            "freezing",
            f"EE still (< {cfg.still_m * 1000:.0f} mm/step) from "
            f"{trace.t[last_move]:.1f} s to the end ({still} steps)",
            last_move,
        )
    return None


def _looping(trace: Trace, _targets: list[str], cfg: SuggestConfig) -> Suggestion | None:
    cells = np.floor(trace.ee_pos / cfg.loop_voxel_m).astype(np.int64)
    visits: dict[tuple, list[int]] = {}
    prev = None
    for i, cell in enumerate(map(tuple, cells)):
        if cell != prev:
            visits.setdefault(cell, []).append(i)
        prev = cell
    cell, entries = max(visits.items(), key=lambda kv: len(kv[1]))
    if len(entries) >= cfg.loop_visits:
        return Suggestion(
            "semantic",
            "repetitive_looping",
            f"EE entered the same {cfg.loop_voxel_m * 100:.0f} cm cell "
            f"{len(entries)} times ({', '.join(f'{trace.t[j]:.1f}' for j in entries[:5])} s)",
            entries[1],
        )
    return None


def _ignored_or_unclear(trace: Trace, targets: list[str], cfg: SuggestConfig) -> Suggestion:
    if targets:
        name = targets[0]
        d = _dist(trace, name)
        if d.min() > cfg.ignore_m:
            return Suggestion(
                "semantic",
                "instruction_ignored",
                f"closest approach to the {name} was {d.min() * 100:.1f} cm "
                f"at {trace.t[int(np.argmin(d))]:.1f} s",
            )
    return Suggestion("unclear", None, "no rule matched the trace")
