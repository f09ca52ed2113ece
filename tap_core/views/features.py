"""What the Features page shows, computed: the dictionaries of a folder (`tap features train`),
per feature its reconstruction row, correlations and generality, its top-activating frames
(rendered again from the stored episodes, with the feature's map over the frame for a spatial
layer), and a steered run beside the unsteered one from one state (`steered_side_by_side`,
which the Perturbation page may call too)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from tap_core.errors import ConfigError
from tap_core.evaluation.rollout import rollout
from tap_core.features.collect import goals
from tap_core.features.data import EpisodeFrames, cached_episode
from tap_core.features.layers import SPATIAL, capture
from tap_core.features.pipeline import TOP_FRAMES
from tap_core.features.report import bundled, dictionary, tables
from tap_core.features.steer import Intervention, SteeredAgent, measures
from tap_core.features.steering_plan import checkpoint_path
from tap_core.model import frames_to_tensor
from tap_core.plotting import overlay
from tap_core.sim import make_env
from tap_core.workspace import default_db_url, workspace_dir

SHOWN = ["feature", "fires", "best_state", "r_state", "best_action", "r_action", "top_episodes",
         "top_tasks", "top_scenarios", "effective_episodes"]


def default_folder() -> Path:
    """The workspace's dictionaries (seeded from fixtures/features)."""
    return workspace_dir() / "features"


def choices(folder: str | Path) -> dict[str, list[str]]:
    """Model -> the layers with a kept dictionary the folder holds."""
    recon, _ = tables(folder)
    kept = recon[recon["kept"].astype(bool)]
    return {m: [layer for layer in g["layer"] if bundled(folder, m, layer)]
            for m, g in kept.groupby("model", sort=False)}


def reconstruction(folder: str | Path, model: str, layer: str) -> dict:
    """The kept dictionary's row of the reconstruction table."""
    recon, _ = tables(folder)
    row = recon[(recon.model == model) & (recon.layer == layer) & recon["kept"].astype(bool)]
    if row.empty:
        raise ConfigError(f"no kept dictionary for {model} / {layer}")
    return row.iloc[0].to_dict()


def feature_table(folder: str | Path, model: str, layer: str) -> pd.DataFrame:
    """A dictionary's live features, the most state-correlated first."""
    _, feats = tables(folder)
    mine = feats[(feats.model == model) & (feats.layer == layer) & (feats.fires > 0)]
    return mine.reindex(mine.r_state.abs().sort_values(ascending=False).index)[SHOWN]


def correlations(folder: str | Path, model: str, layer: str, feature: int) -> pd.DataFrame:
    """One feature's r with every quantity (state, task, action), as rows."""
    _, feats = tables(folder)
    row = feats[(feats.model == model) & (feats.layer == layer) & (feats.feature == feature)]
    if row.empty:
        raise ConfigError(f"{model} / {layer} has no feature {feature}")
    r = row.iloc[0][[c for c in feats.columns if c.startswith("r:")]].astype(float)
    return pd.DataFrame({"quantity": [c[2:] for c in r.index], "r": r.to_numpy()})


@lru_cache(maxsize=4)
def _model(folder: str, model: str, layer: str):
    from tap_core import checkpoint  # heavy: torch

    sae, meta = dictionary(folder, model, layer)
    return checkpoint.load(checkpoint_path(meta.get("checkpoint"))).eval(), sae


def feature_map(policy, sae, ep: EpisodeFrames, t: int, layer: str, feature: int
                ) -> np.ndarray | None:
    """The feature's activation over the frame's positions, upsampled to the frame and scaled
    to [0, 1] (None for a layer that is not spatial)."""
    if layer not in SPATIAL:
        return None
    rows, _ = capture(policy, frames_to_tensor(ep.frames[t: t + 1]), goals(policy, ep, t, t + 1))
    with torch.no_grad():
        z = sae.encode(rows[layer][0].float())[:, feature].numpy()
    side = int(round(np.sqrt(len(z))))
    grid = z.reshape(side, side)
    size = ep.frames.shape[1]
    up = np.kron(grid, np.ones((size // side, size // side)))
    return up / up.max() if up.max() > 0 else up


@dataclass
class TopFrame:
    image: np.ndarray  # the frame, with the feature's map over it for a spatial layer
    caption: str


def top_frames(folder: str | Path, model: str, layer: str, feature: int, n: int = 6,
               store: str | None = None) -> list[TopFrame]:
    """The feature's most active frames, rendered again from the results store's episodes."""
    top = pd.read_csv(Path(folder) / TOP_FRAMES)
    top = top[(top.model == model) & (top.layer == layer) & (top.feature == feature)].head(n)
    policy, sae = _model(str(folder), model, layer)
    out = []
    for _, row in top.iterrows():
        ep = cached_episode(str(row.uid), store or default_db_url(),
                            workspace_dir() / "features" / "frames")
        t = int(row.t)
        cam = feature_map(policy, sae, ep, t, layer, feature)
        image = ep.frames[t] if cam is None else overlay(ep.frames[t], cam)
        out.append(TopFrame(image, f"{ep.task} · {ep.scenario} · episode {ep.episode_id} · "
                                   f"step {t} · z={row.activation:.2f}"))
    return out


@dataclass
class SideBySide:
    """An unsteered and a steered run from one state."""

    frames: np.ndarray  # (T, H, 2W, 3): unsteered left, steered right
    measures: pd.DataFrame  # one row per run: success and the steering measures
    intervention: str


def steered_side_by_side(folder: str | Path, model: str, layer: str, feature: int, task: str,
                         seed: int, alpha: float = 4.0, ablate: bool = False,
                         scenario: str = "standard") -> SideBySide:
    """The model from `seed`'s initial state, unsteered and with the feature steered (alpha x
    its typical activation) or ablated."""
    from tap_core.evaluation.live import side_by_side  # heavy: rerun, gradcam
    from tap_core.policies import NativePolicy  # heavy: torch

    _, feats = tables(folder)
    row = feats[(feats.model == model) & (feats.layer == layer) & (feats.feature == feature)]
    if row.empty:
        raise ConfigError(f"{model} / {layer} has no feature {feature}")
    model_, sae = _model(str(folder), model, layer)
    policy = NativePolicy(model_, model)
    what = Intervention(layer, feature, "ablate" if ablate else "add", alpha,
                        float(row.iloc[0].typical))
    runs, rows = [], []
    for name, w in (("unsteered", None), (what.name, what)):
        env = make_env(task, scenario, seed=seed)
        try:
            agent = SteeredAgent(policy, {layer: sae}, w)
            result = rollout(env, agent, seed)
        finally:
            env.close()
        runs.append(result.frames)
        rows.append({"run": name, "success": bool(result.success),
                     **measures(np.array(agent.log), result.actions)})
    return SideBySide(side_by_side(runs), pd.DataFrame(rows), what.name)


def feature_label(table: pd.DataFrame, feature: int) -> str:
    """How the feature picker names a feature: its number, best quantity and generality."""
    row = table[table.feature == feature].iloc[0]
    return (f"#{feature} · {row.best_state} r={row.r_state:+.2f} · "
            f"{row.best_action} r={row.r_action:+.2f} · {row.top_episodes} episodes")


def generality(table: pd.DataFrame, feature: int) -> pd.DataFrame:
    """A feature's generality figures as (what, value) rows."""
    row = table[table.feature == feature].iloc[0]
    names = {"fires": "share of frames it fires on", "top_episodes": "episodes in its top 50",
             "top_tasks": "tasks in its top 50", "top_scenarios": "scenarios in its top 50",
             "effective_episodes": "effective episodes of its activation"}
    return pd.DataFrame({"what": list(names.values()),
                         "value": [f"{float(row[k]):.3g}" for k in names]})
