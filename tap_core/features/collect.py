"""A model's layer rows on a set of stored episodes' frames, and what each frame shows: the
frame table (episode, step, task, scenario, phase of the task, the simulator's state and
velocities, the env's action) beside each layer's rows and the model's own action."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from tap_core.constants import CONTROL_HZ
from tap_core.features.data import EpisodeFrames
from tap_core.features.readers import reader_of
from tap_core.model import ACTION_NAMES, TapPolicy

BATCH = 128  # frames per forward pass (a reader may ask for fewer)
STATE = ("ee_x", "ee_y", "ee_z", "ee_vx", "ee_vy", "ee_vz", "ee_speed", "gripper",
         "gripper_v", "target_dist", "phase")  # per-frame simulator quantities
ACTIONS = tuple(f"a_{n}" for n in ACTION_NAMES)  # the env's action per frame


@dataclass
class Activations:
    """Rows per layer (phi_map: (N, h*w, C) float16; others (N, d) float32) for N frames,
    the model's action per frame (N, 7; normalised, a served policy's in env units) and the
    frame table (N rows)."""

    model: str
    layers: dict[str, np.ndarray]
    actions: np.ndarray
    frames: pd.DataFrame

    def rows(self, layer: str) -> np.ndarray:
        """A layer's rows, flat (spatial layers: one per position)."""
        x = self.layers[layer]
        return x.reshape(-1, x.shape[-1]).astype(np.float32) if x.ndim == 3 else x


def frame_table(episodes: Sequence[EpisodeFrames], control_hz: float = CONTROL_HZ
                ) -> pd.DataFrame:
    """One row per frame o_0 .. o_{T-1} of each episode: what it shows and the action taken."""
    parts = []
    for i, ep in enumerate(episodes):
        t = np.arange(ep.num_steps)
        ee, grip = ep.ee_pos.astype(float), ep.gripper.astype(float)
        vel = np.diff(ee, axis=0) * control_hz  # o_t -> o_{t+1}, m/s
        df = pd.DataFrame({"episode": i, "t": t, "uid": ep.uid, "episode_id": ep.episode_id,
                           "source": ep.source, "task": ep.task, "scenario": ep.scenario,
                           "success": ep.success, "instruction": ep.instruction})
        df[["ee_x", "ee_y", "ee_z"]] = ee[:-1]
        df[["ee_vx", "ee_vy", "ee_vz"]] = vel
        df["ee_speed"] = np.linalg.norm(vel, axis=1)
        df["gripper"] = grip[:-1]
        df["gripper_v"] = np.diff(grip) * control_hz
        df["target_dist"] = np.linalg.norm(ep.target_pos[:-1] - ee[:-1], axis=1)
        df["phase"] = t / max(ep.num_steps - 1, 1)
        df[list(ACTIONS)] = ep.actions
        parts.append(df)
    return pd.concat(parts, ignore_index=True)


def batches(episodes: Sequence[EpisodeFrames], size: int = BATCH):
    """(episode, lo, hi) spans of at most `size` frames, in frame-table order."""
    for ep in episodes:
        for lo in range(0, ep.num_steps, size):
            yield ep, lo, min(lo + size, ep.num_steps)


def collect(reader, model: str, episodes: Sequence[EpisodeFrames],
            progress: bool = True) -> Activations:
    """Every layer's rows and the model's action on the episodes' frames; `reader` is a
    reader of tap_core.features.readers (or a TapPolicy, read natively)."""
    if isinstance(reader, TapPolicy):
        reader = reader_of(reader)
    out: dict[str, list[np.ndarray]] = {k: [] for k in reader.layers}
    acts = []
    for ep, lo, hi in tqdm(list(batches(episodes, reader.batch)), desc=f"{model} activations",
                           disable=not progress):
        rows, a = reader.capture(ep, lo, hi)
        for k in reader.layers:
            out[k].append(rows[k].cpu().numpy().astype(np.float16 if k == "phi_map"
                                                       else np.float32))
        acts.append(a.cpu().numpy())
    return Activations(model, {k: np.concatenate(v) for k, v in out.items()},
                       np.concatenate(acts), frame_table(episodes))


def held_out(frames: pd.DataFrame, fraction: float, seed: int) -> np.ndarray:
    """A mask of the frames whose episode is held out (a `fraction` of episodes)."""
    eps = frames["episode"].unique()
    rng = np.random.default_rng(seed)
    out = rng.permutation(eps)[: max(1, round(fraction * len(eps)))]
    return frames["episode"].isin(out).to_numpy()


def encode_frames(sae, x: np.ndarray, batch: int = 4096) -> np.ndarray:
    """Sparse codes of rows x; spatial rows (N, P, d) give per-frame maxima and per-position
    codes are left out (see `spatial_codes`)."""
    spatial = x.ndim == 3
    rows = x.reshape(-1, x.shape[-1]) if spatial else x
    out = []
    with torch.no_grad():
        for lo in range(0, len(rows), batch):
            out.append(sae.encode(torch.as_tensor(rows[lo: lo + batch], dtype=torch.float32))
                       .numpy())
    z = np.concatenate(out)
    return z.reshape(x.shape[0], x.shape[1], -1).max(1) if spatial else z
