"""What each dictionary feature goes with: its Pearson correlation, over frames, with the
simulator's state (end-effector position and velocity, gripper opening and its velocity, the
distance to the target, the phase of the task), with the task's identity and with each action
dimension; and its generality (Swann et al., 2026's question: does it fire across episodes,
tasks and scenes, or memorise one demonstration?). A spatial layer's feature is read per frame
as its largest activation over positions."""

from __future__ import annotations

import numpy as np
import pandas as pd

from tap_core.features.collect import ACTIONS, STATE

TOP = 50  # top-activating frames a generality count looks at
MEMORISED = 2  # a feature whose top frames come from this many episodes or fewer memorises


def quantities(frames: pd.DataFrame) -> pd.DataFrame:
    """The per-frame quantities features are correlated with: STATE, task one-hots, ACTIONS."""
    tasks = pd.get_dummies(frames["task"], prefix="task", dtype=float)
    return pd.concat([frames[list(STATE)], tasks, frames[list(ACTIONS)]], axis=1).astype(float)


def correlations(z: np.ndarray, q: pd.DataFrame) -> pd.DataFrame:
    """Pearson r (features x quantities); a constant feature or quantity gives NaN."""
    zc = z - z.mean(0)
    qv = q.to_numpy(float)
    qv = np.where(np.isnan(qv), np.nanmean(qv, 0), qv)
    qc = qv - qv.mean(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (zc.T @ qc) / np.outer(np.linalg.norm(zc, axis=0), np.linalg.norm(qc, axis=0))
    return pd.DataFrame(r, columns=q.columns)


def generality(z: np.ndarray, frames: pd.DataFrame, top: int = TOP) -> pd.DataFrame:
    """Per feature: how often it fires, its typical (95th percentile) activation, from how many distinct episodes, tasks and scenarios
    its `top` most active frames come, and the effective number of episodes of its activation
    mass (exp of the entropy of its share per episode)."""
    episode = frames["episode"].to_numpy()
    n_ep = int(episode.max()) + 1 if len(episode) else 0
    mass = np.zeros((n_ep, z.shape[1]))
    np.add.at(mass, episode, z)
    share = mass / np.clip(mass.sum(0), 1e-12, None)
    with np.errstate(divide="ignore", invalid="ignore"):
        entropy = -np.nansum(np.where(share > 0, share * np.log(share), 0.0), axis=0)
    rows = []
    cols = {c: frames[c].to_numpy() for c in ("episode", "task", "scenario")}
    for f in range(z.shape[1]):
        col = z[:, f]
        idx = np.argsort(-col)[:top]
        idx = idx[col[idx] > 0]
        on = col[col > 0]
        rows.append({"feature": f, "fires": float((col > 0).mean()),
                     "typical": float(np.percentile(on, 95)) if len(on) else 0.0,
                     "top_episodes": len(set(cols["episode"][idx])),
                     "top_tasks": len(set(cols["task"][idx])),
                     "top_scenarios": len(set(cols["scenario"][idx])),
                     "effective_episodes": float(np.exp(entropy[f])) if mass[:, f].sum() > 0
                     else 0.0})
    return pd.DataFrame(rows)


def top_frames(z: np.ndarray, frames: pd.DataFrame, n: int = 6) -> pd.DataFrame:
    """Per live feature, its n most active frames: feature, rank, activation and the frame's
    episode uid, results-store id and step."""
    rows = []
    for f in np.flatnonzero(z.max(0) > 0):
        idx = np.argsort(-z[:, f])[:n]
        idx = idx[z[idx, f] > 0]
        for rank, i in enumerate(idx):
            rows.append({"feature": int(f), "rank": rank, "activation": float(z[i, f]),
                         "uid": frames.at[i, "uid"], "episode_id": int(frames.at[i, "episode_id"]),
                         "t": int(frames.at[i, "t"])})
    return pd.DataFrame(rows, columns=["feature", "rank", "activation", "uid", "episode_id", "t"])


def describe(z: np.ndarray, frames: pd.DataFrame) -> pd.DataFrame:
    """One row per feature: generality, its best-correlated state quantity and action
    dimension (name and r), and its r with every quantity (columns `r:<quantity>`)."""
    r = correlations(z, quantities(frames))
    table = generality(z, frames)
    for group, names in (("state", [c for c in r.columns if c not in ACTIONS]),
                         ("action", list(ACTIONS))):
        sub = r[names].abs().fillna(-1)
        best = sub.idxmax(axis=1)
        table[f"best_{group}"] = best.to_numpy()
        table[f"r_{group}"] = [r.at[i, b] for i, b in best.items()]
    table["memorised"] = (table["top_episodes"] <= MEMORISED) & (table["fires"] > 0)
    return pd.concat([table, r.add_prefix("r:")], axis=1)


def summary(table: pd.DataFrame) -> dict[str, float]:
    """Over a dictionary's live features: the median effective episodes and top episodes,
    and the share that memorise (top frames from MEMORISED episodes or fewer)."""
    live = table[table["fires"] > 0]
    if live.empty:
        return {"live": 0, "median_effective_episodes": float("nan"),
                "median_top_episodes": float("nan"), "memorised": float("nan")}
    return {"live": int(len(live)),
            "median_effective_episodes": float(live["effective_episodes"].median()),
            "median_top_episodes": float(live["top_episodes"].median()),
            "memorised": float(live["memorised"].mean())}
