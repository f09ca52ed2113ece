"""Steering and ablation in closed loop: a forward hook adds alpha times a feature's decoder
direction to its layer (alpha in units of the feature's typical activation, its 95th
percentile when active), or removes the feature's share of the layer (`ablate`: the layer
minus z_f times its direction, the dictionary's error kept), while the policy acts in the
MuJoCo scene. The policy is any whose layers a reader of tap_core.features.readers edits
(a native checkpoint's four layers, a qwen_fast policy's `hidden`); a served one is refused
by name before any episode runs. Each steered episode starts from the same seed, and so the same initial state,
as an unsteered one, so every measure is compared in pairs: Wilcoxon's signed-rank test and a
paired bootstrap interval of the mean difference; success by the exact McNemar test."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from scipy import stats
from tqdm import tqdm

from tap_core.constants import CONTROL_HZ
from tap_core.errors import ConfigError
from tap_core.evaluation.protocol import SPLITS
from tap_core.evaluation.rollout import rollout, rollout_env
from tap_core.features.readers import reader_of
from tap_core.features.sae import TopKSAE
from tap_core.model import ACTION_NAMES

MEASURES = ("ee_x", "ee_y", "ee_z", "ee_vx", "ee_vy", "ee_vz", "ee_speed", "gripper",
            "gripper_v", "target_dist", "first_close", *(f"a_{n}" for n in ACTION_NAMES))
CLOSED = 0.5  # a gripper opening below this share of its first value counts as closing


@dataclass(frozen=True)
class Intervention:
    """What a hook does to one feature: `add` alpha x its typical activation x its direction
    (at every position of a spatial layer), or `ablate` it."""

    layer: str
    feature: int
    mode: str = "add"  # add | ablate
    alpha: float = 0.0
    typical: float = 1.0  # the feature's 95th-percentile activation when active

    def __post_init__(self) -> None:
        if self.mode not in ("add", "ablate"):
            raise ConfigError(f"an intervention adds or ablates, not {self.mode!r}")

    @property
    def name(self) -> str:
        what = "ablate" if self.mode == "ablate" else f"{self.alpha:+g}"
        return f"{self.layer}#{self.feature} {what}"

    def edit(self, sae: TopKSAE):
        """The rows' edit this intervention makes."""
        if not 0 <= self.feature < sae.cfg.n_features:
            raise ConfigError(f"feature {self.feature} is not one of the dictionary's "
                              f"{sae.cfg.n_features}")
        d = sae.direction(self.feature)
        if self.mode == "add":
            vec = self.alpha * self.typical * d
            return lambda rows: rows + vec.to(rows.dtype)

        def ablate(rows: torch.Tensor) -> torch.Tensor:
            z = sae.encode(rows.float())[:, self.feature: self.feature + 1]
            return rows - (z * d).to(rows.dtype)
        return ablate


class SteeredAgent:
    """A policy (a NativePolicy, a qwen_fast policy) acting with an intervention (or none),
    recording the state it meets."""

    def __init__(self, policy, saes: dict[str, TopKSAE] | None = None,
                 what: Intervention | None = None):
        self.policy, self.what = policy, what
        self.reader = reader_of(policy)
        self.edit = what.edit((saes or {})[what.layer]) if what is not None else None
        if what is not None:
            self.reader.steering(what.layer, self.edit)  # refused here, before an episode

    def reset(self, env) -> None:
        self.env, self.instruction = env, env.instruction
        self.target = next((n for n, r in env.roles.items() if r == "target"), None)
        self.log: list[np.ndarray] = []

    def act(self, obs) -> np.ndarray:
        env = self.env
        tgt = env.object_pos(self.target) if self.target else np.full(3, np.nan)
        self.log.append(np.r_[env.ee_pos(), env.gripper_opening(), tgt])
        if self.what is None:
            action = self.policy.predict(obs.rgb[None], instruction=[self.instruction])
        else:
            with self.reader.steering(self.what.layer, self.edit):
                action = self.policy.predict(obs.rgb[None], instruction=[self.instruction])
        return np.asarray(action[0], dtype=np.float64)


def measures(log: np.ndarray, actions: np.ndarray, control_hz: float = CONTROL_HZ) -> dict:
    """One episode's means over its steps of MEASURES (first_close: the step the gripper
    first closed below CLOSED of its opening, or the episode's length)."""
    ee, grip, tgt = log[:, :3], log[:, 3], log[:, 4:7]
    vel = np.diff(ee, axis=0) * control_hz if len(ee) > 1 else np.zeros((1, 3))
    closed = np.flatnonzero(grip < CLOSED * grip[0]) if grip[0] > 0 else np.array([])
    out = {"ee_x": ee[:, 0].mean(), "ee_y": ee[:, 1].mean(), "ee_z": ee[:, 2].mean(),
           "ee_vx": vel[:, 0].mean(), "ee_vy": vel[:, 1].mean(), "ee_vz": vel[:, 2].mean(),
           "ee_speed": np.linalg.norm(vel, axis=1).mean(), "gripper": grip.mean(),
           "gripper_v": (np.diff(grip) * control_hz).mean() if len(grip) > 1 else 0.0,
           "target_dist": np.nanmean(np.linalg.norm(tgt - ee, axis=1)),
           "first_close": float(closed[0]) if len(closed) else float(len(grip))}
    out |= {f"a_{n}": float(actions[:, i].mean()) for i, n in enumerate(ACTION_NAMES)}
    return {k: float(v) for k, v in out.items()}


def run(policy, saes: dict[str, TopKSAE], interventions: Sequence[Intervention],
        tasks: Sequence[str], episodes: int, split: str = "test", scenario: str = "standard",
        progress: bool = True, max_steps: int | None = None) -> pd.DataFrame:
    """One row per (condition, task, seed): the unsteered run ("none") and each intervention
    from the same `episodes` seeds of `split` per task, with success and MEASURES (at most
    `max_steps` steps an episode, when given, else the task's limit)."""
    seeds = SPLITS[split][:episodes]
    conditions = [None, *interventions]
    rows = []
    bar = tqdm(total=len(tasks) * len(seeds) * len(conditions), desc="steering",
               unit="episode", disable=not progress)
    for task in tasks:
        for seed in seeds:
            env = rollout_env(task, scenario, seed=seed)
            if max_steps is not None:
                env.max_steps = min(env.max_steps, int(max_steps))
            for what in conditions:
                agent = SteeredAgent(policy, saes, what)
                result = rollout(env, agent, seed)
                rows.append({"condition": what.name if what else "none", "task": task,
                             "seed": seed, "success": bool(result.success),
                             **measures(np.array(agent.log), result.actions)})
                bar.update()
            env.close()
    bar.close()
    return pd.DataFrame(rows)


def paired(table: pd.DataFrame, condition: str, measure: str, n_boot: int = 2000,
           seed: int = 0) -> dict:
    """A condition against "none" on one measure over the paired episodes: mean difference,
    its paired bootstrap 95% interval and Wilcoxon's p (McNemar's exact p for success)."""
    key = ["task", "seed"]
    base = table[table.condition == "none"].set_index(key)[measure]
    mine = table[table.condition == condition].set_index(key)[measure]
    both = base.index.intersection(mine.index)
    diff = (mine.loc[both].astype(float) - base.loc[both].astype(float)).to_numpy()
    if not len(diff):
        raise ConfigError(f"no episode pairs for {condition!r}")
    rng = np.random.default_rng(seed)
    boot = diff[rng.integers(0, len(diff), (n_boot, len(diff)))].mean(1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    if measure == "success":
        gained, lost = int((diff > 0).sum()), int((diff < 0).sum())
        p = stats.binomtest(gained, gained + lost).pvalue if gained + lost else 1.0
    else:
        p = stats.wilcoxon(diff).pvalue if np.any(diff != 0) else 1.0
    return {"condition": condition, "measure": measure, "n": int(len(diff)),
            "delta": float(diff.mean()), "lo": float(lo), "hi": float(hi), "p": float(p)}
