"""25 Hz -> 5 Hz resampling of episodes.

A 5 Hz action is the composition of the skipped 25 Hz deltas: translations
summed, rotations composed (each delta applied after the previous one, in the
world frame, as the controller applies them), the last gripper command kept.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from tap_core.data.episode import Episode
from tap_core.errors import DataError


def compose_actions(actions: np.ndarray) -> np.ndarray:
    """Compose consecutive delta-EE actions (k, 7) into one (7,) action."""
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 2 or actions.shape[1] != 7 or len(actions) == 0:
        raise DataError(f"compose_actions needs a (k, 7) array with k >= 1, got {actions.shape}")
    rotation = Rotation.identity()
    for rotvec in actions[:, 3:6]:
        rotation = Rotation.from_rotvec(rotvec) * rotation
    out = np.empty(7)
    out[:3] = actions[:, :3].sum(axis=0)
    out[3:6] = rotation.as_rotvec()
    out[6] = actions[-1, 6]
    return out.astype(np.float32)


def downsample(episode: Episode, factor: int = 5) -> Episode:
    """Keep every `factor`-th observation and compose the actions between them.

    Trailing steps that do not fill a whole group are dropped; how many is
    recorded in the result's meta (`dropped_tail_steps`)."""
    if factor < 1:
        raise DataError(f"downsample factor must be >= 1, got {factor}")
    if factor == 1:
        return episode
    groups = episode.num_steps // factor
    if groups == 0:
        raise DataError(
            f"episode of {episode.num_steps} steps is shorter than one {factor}-step group"
        )
    used = groups * factor
    actions = np.stack(
        [compose_actions(episode.actions[i : i + factor]) for i in range(0, used, factor)]
    )
    keep = slice(0, used + 1, factor)
    meta = dict(episode.meta)
    meta.update(
        source_control_hz=episode.control_hz,
        downsample_factor=factor,
        dropped_tail_steps=episode.num_steps - used,
    )
    return dataclasses.replace(
        episode,
        frames=np.asarray(episode.frames[keep]),
        actions=actions,
        states=np.asarray(episode.states[keep]),
        seg=None if episode.seg is None else np.asarray(episode.seg[keep]),
        control_hz=episode.control_hz / factor,
        meta=meta,
    )
