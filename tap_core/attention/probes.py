"""Representation probes: what a policy's features encode, and how far training moved them.

- `ridge_probe`: a ridge regression from features to a target, cross-validated with whole
  episodes held out (GroupKFold), its held-out R² per target dimension with a bootstrap 95%
  interval over the held-out episodes.
- `linear_cka` and `within_task_cka`: linear CKA (Kornblith et al., 2019) between two models'
  features of the same frames; within task, each task's mean is removed first, so the score is
  not the trivial "which task is this" that an instruction's FiLM makes global CKA.
- `weight_distance`: per module, the relative L2 distance of a model's weights from another's
  (its initialisation, or its parent checkpoint).
- `features` and `targets` read them off episodes: phi's pooled map, the keypoint tokens and
  f_theta's readout; the end-effector position, the gripper opening, the target's and the
  gripper-to-target position in the frame (from the segmentation) and the expert action.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import pandas as pd
import torch
from matplotlib.figure import Figure
from sklearn.linear_model import RidgeCV
from sklearn.model_selection import GroupKFold
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from tap_core.data.episode import Episode, list_episodes, read_meta
from tap_core.errors import AnalysisError
from tap_core.jsontypes import is_int
from tap_core.model import POLICY_MODULES, Stage, TapPolicy, frames_to_tensor, initial_policy
from tap_core.sim import CATEGORIES

FEATURES = ("phi_pooled", "keypoints", "readout")
TARGETS = ("ee_pos", "gripper_opening", "target_px", "gripper_to_target_px", "action")
ALPHAS = (0.1, 1.0, 10.0, 100.0, 1000.0)  # ridge strengths, chosen inside each training fold
MODULES = POLICY_MODULES  # what the weight distances are per


# ----------------------------------------------------------------------------- probes
MIN_EPISODES = 5  # episodes a representation probe holds out (2 gave an R² of -74,375)


def ridge_probe(x: np.ndarray, y: np.ndarray, groups: Sequence, *, n_splits: int = 5,
                n_boot: int = 1000, seed: int = 0, min_episodes: int = 2) -> pd.DataFrame:
    """Held-out R² of a ridge probe from x (N, F) to each column of y (N, K): features
    standardised and alpha chosen on the training folds only, every episode (`groups`) held
    out once. Per column: r2 over all held-out predictions, and lo / hi, the 2.5 / 97.5
    percentiles of r2 over bootstrap resamples of the held-out episodes. Fewer than
    `min_episodes` episodes are refused (the representation probes ask for MIN_EPISODES)."""

    x, y, groups = np.asarray(x, float), np.asarray(y, float), np.asarray(groups)
    y = y[:, None] if y.ndim == 1 else y
    if len(x) != len(y) or len(x) != len(groups):
        raise AnalysisError(f"probe: {len(x)} feature rows, {len(y)} targets, {len(groups)} "
                            "groups; one each per frame")
    names = np.unique(groups)
    if len(names) < max(2, min_episodes):
        raise AnalysisError(f"probe: episode-grouped cross-validation needs "
                            f"{max(2, min_episodes)} or more episodes, got {len(names)}: with "
                            "fewer, a held-out R² measures the episodes, not the features")
    pred = np.zeros_like(y)
    for train, test in GroupKFold(min(n_splits, len(names))).split(x, y, groups):
        model = make_pipeline(StandardScaler(), RidgeCV(alphas=ALPHAS))
        pred[test] = model.fit(x[train], y[train]).predict(x[test]).reshape(len(test), -1)
    rng = np.random.default_rng(seed)
    rows = [np.flatnonzero(groups == g) for g in names]
    boot = []
    for _ in range(n_boot):
        idx = np.concatenate([rows[i] for i in rng.integers(0, len(rows), len(rows))])
        boot.append(_r2(y[idx], pred[idx]))
    with warnings.catch_warnings():  # a constant target has no R²: its bounds stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, hi = np.nanpercentile(np.array(boot), [2.5, 97.5], axis=0)
    return pd.DataFrame({"dim": range(y.shape[1]), "r2": _r2(y, pred), "lo": lo, "hi": hi})


def _r2(y: np.ndarray, pred: np.ndarray) -> np.ndarray:
    ss = ((y - y.mean(0)) ** 2).sum(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ss > 0, 1 - ((y - pred) ** 2).sum(0) / ss, np.nan)


def linear_cka(x: np.ndarray, y: np.ndarray) -> float:
    """Linear CKA between features of the same N frames: 1 for features equal up to a rotation
    and an isotropic scale, near 0 for unrelated ones."""
    x = np.asarray(x, float) - np.asarray(x, float).mean(0)
    y = np.asarray(y, float) - np.asarray(y, float).mean(0)
    if len(x) != len(y):
        raise AnalysisError(f"CKA needs the same frames: {len(x)} against {len(y)} rows")
    cross = np.linalg.norm(y.T @ x) ** 2
    norm = np.linalg.norm(x.T @ x) * np.linalg.norm(y.T @ y)
    return float(cross / norm) if norm > 0 else float("nan")


def within_task_cka(x: np.ndarray, y: np.ndarray, tasks: Sequence) -> float:
    """Linear CKA after removing each task's mean from both feature sets."""
    tasks = np.asarray(tasks)
    x, y = np.asarray(x, float).copy(), np.asarray(y, float).copy()
    for t in np.unique(tasks):
        x[tasks == t] -= x[tasks == t].mean(0)
        y[tasks == t] -= y[tasks == t].mean(0)
    return linear_cka(x, y)


@torch.no_grad()
def weight_distance(model: torch.nn.Module, reference: torch.nn.Module,
                    modules: Sequence[str] = MODULES) -> dict[str, float]:
    """Per module: ||w - w_ref|| / ||w_ref|| over its parameters (0: unchanged)."""
    ours, theirs = dict(model.named_parameters()), dict(reference.named_parameters())
    out = {}
    for module in modules:
        keys = [k for k in ours if k.startswith(f"{module}.")]
        if not keys or any(k not in theirs or theirs[k].shape != ours[k].shape for k in keys):
            raise AnalysisError(f"weight distance: module {module!r} differs in structure")
        diff = sum(float((ours[k] - theirs[k]).pow(2).sum()) for k in keys)
        ref = sum(float(theirs[k].pow(2).sum()) for k in keys)
        out[module] = float(np.sqrt(diff / ref)) if ref > 0 else float("nan")
    return out


def training_seed(policy: TapPolicy) -> int | None:
    """The seed a checkpoint's sidecar says it was trained with (an untrusted file: None
    unless it is a non-negative integer)."""
    cfg = (getattr(policy, "provenance", None) or {}).get("train_config")
    seed = cfg.get("seed") if isinstance(cfg, dict) else None
    return seed if is_int(seed) and seed >= 0 else None


def weight_table(models: dict[str, TapPolicy]) -> pd.DataFrame:
    """Per-module weight distance (weight_distance) of each model from its initialisation
    (when its sidecar gives the training seed) and from each other model: model, reference,
    one column per module; a module whose structure differs is NaN."""
    rows = []
    for name, model in models.items():
        refs = {other: m for other, m in models.items() if other != name}
        seed = training_seed(model)
        if seed is not None:
            refs = {f"initialisation (seed {seed})": initial_policy(model.cfg, seed)} | refs
        for ref_name, ref in refs.items():
            row = {"model": name, "reference": ref_name}
            for module in MODULES:
                try:
                    row |= weight_distance(model, ref, (module,))
                except AnalysisError:
                    row[module] = float("nan")
            rows.append(row)
    return pd.DataFrame(rows, columns=["model", "reference", *MODULES])


# ----------------------------------------------------------------------------- episodes
@torch.no_grad()
def features(policy: TapPolicy, episode: Episode) -> dict[str, np.ndarray]:
    """phi's pooled feature map (T, C), the keypoint tokens' (x, y) per channel (T, 2C) and
    f_theta's readout (T, D) on the frames o_0 .. o_{T-1}: with the instruction for a Stage 2 /
    BC policy, with the next frame as the goal for Stage 1."""
    obs = frames_to_tensor(np.asarray(episode.frames[:-1]))
    film = None
    if policy.stage != Stage.INVERSE_DYNAMICS:
        if not episode.instruction:
            raise AnalysisError("a Stage 2 / BC policy's features need the episode's "
                                "instruction; this episode has none")
        ids = policy.encode_instruction([episode.instruction] * len(obs))
        words, padding, film = policy.psi(ids)
    phi = policy.phi
    fmap = phi.feature_map(obs, film)
    attn = torch.softmax(fmap.flatten(2) / phi.temperature, dim=-1)
    out = {"phi_pooled": fmap.mean(dim=(2, 3)).numpy(),
           "keypoints": (attn @ phi.grid_coords).flatten(1).numpy()}
    tokens = phi(obs, film)
    if film is None:
        goal = phi(frames_to_tensor(np.asarray(episode.frames[1:])))
        readout = policy.f_theta(tokens, goal, "goal_frame")
    else:
        readout = policy.f_theta(tokens, words, "goal_instruction", padding)
    out["readout"] = readout.numpy()
    return out


def targets(episode: Episode) -> dict[str, np.ndarray]:
    """What a probe predicts at frames 0 .. T-1; a frame where the target or the gripper is
    out of view has NaN in the targets that need them."""
    states = np.asarray(episode.states[:-1], float)
    out = {"ee_pos": states[:, :3], "gripper_opening": states[:, 6:7],
           "action": np.asarray(episode.actions, float)}
    if episode.seg is not None:
        seg = np.asarray(episode.seg[:-1])
        size = np.array(seg.shape[1:], float)
        target = np.stack([_centroid(s, "target") for s in seg]) / size
        gripper = np.stack([_centroid(s, "gripper") for s in seg]) / size
        out["target_px"], out["gripper_to_target_px"] = target, target - gripper
    return out


def _centroid(seg: np.ndarray, category: str) -> np.ndarray:
    pixels = np.argwhere(seg == CATEGORIES.index(category))
    return pixels.mean(0) if len(pixels) else np.full(2, np.nan)


def probe_episodes(root) -> list:
    """The episodes under `root` a probe can use: instructed, with segmentation (name order)."""
    return [p for p in list_episodes(root)
            if read_meta(p).get("instruction") and read_meta(p).get("has_seg")]


def phi_r2_table(table: pd.DataFrame) -> pd.DataFrame:
    """The held-out R² of phi's pooled map, one row per target and a column per model."""
    return table[table["features"] == "phi_pooled"].pivot(index="target", columns="model",
                                                          values="r2")


def model_features(models: dict[str, TapPolicy], episodes: Sequence[tuple[str, Episode]],
                   progress=None) -> dict[str, list[dict[str, np.ndarray]]]:
    """Each model's `features` on each episode, computed once for the probes and the CKA."""
    out = {}
    for m, (name, policy) in enumerate(models.items()):
        out[name] = [features(policy, ep) for _, ep in episodes]
        if progress:
            progress(m + 1, len(models))
    return out


def probe_table(feats: dict[str, list[dict[str, np.ndarray]]],
                episodes: Sequence[tuple[str, Episode]], *, n_boot: int = 1000) -> pd.DataFrame:
    """Ridge probes of every model's features (FEATURES; `model_features`) to every target
    (TARGETS) over the episodes, episode-grouped; one row per (model, features, target) with
    the mean R² over the target's dimensions and its bootstrap interval (the mean of the
    per-dimension bounds), the per-dimension R² and the frame count. Fewer than MIN_EPISODES
    episodes are refused; a target fewer of them show gets no row."""
    if len(episodes) < MIN_EPISODES:
        raise AnalysisError(f"probes need {MIN_EPISODES} or more episodes, got "
                            f"{len(episodes)}: with fewer, a held-out R² measures the "
                            "episodes, not the features")
    tgt = [targets(ep) for _, ep in episodes]
    groups = np.concatenate([[n] * len(t["action"]) for (n, _), t in
                             zip(episodes, tgt, strict=True)])
    rows = []
    for name, per_episode in feats.items():
        for kind in FEATURES:
            x = np.concatenate([f[kind] for f in per_episode])
            for target in TARGETS:
                if not all(target in t for t in tgt):
                    continue
                y = np.concatenate([t[target] for t in tgt])
                keep = np.isfinite(y).all(1)
                if len(np.unique(groups[keep])) < MIN_EPISODES:
                    continue  # too few episodes show this target: no row, rather than noise
                r = ridge_probe(x[keep], y[keep], groups[keep], n_boot=n_boot,
                                min_episodes=MIN_EPISODES)
                rows.append({"model": name, "features": kind, "target": target,
                             "r2": float(r["r2"].mean()), "lo": float(r["lo"].mean()),
                             "hi": float(r["hi"].mean()),
                             "r2_per_dim": " ".join(f"{v:.3f}" for v in r["r2"]),
                             "frames": int(keep.sum())})
    return pd.DataFrame(rows)


def cka_table(feats: dict[str, list[dict[str, np.ndarray]]],
              episodes: Sequence[tuple[str, Episode]], kind: str = "phi_pooled") -> pd.DataFrame:
    """Within-task (and global) linear CKA of every pair of models' `kind` features on the
    same frames."""
    x = {n: np.concatenate([f[kind] for f in per_episode]) for n, per_episode in feats.items()}
    tasks = np.concatenate([[ep.task or name] * ep.num_steps for name, ep in episodes])
    names = list(x)
    return pd.DataFrame([{"a": a, "b": b, "features": kind,
                          "within_task_cka": within_task_cka(x[a], x[b], tasks),
                          "global_cka": linear_cka(x[a], x[b])}
                         for i, a in enumerate(names) for b in names[i + 1:]])


def probe_figure(table: pd.DataFrame):
    """Held-out R² per target, one panel per feature set, a bar per model with its bootstrap
    95% interval."""
    kinds = [k for k in FEATURES if k in set(table["features"])]
    fig = Figure(figsize=(4.2 * len(kinds), 3.4), layout="constrained")
    axes = fig.subplots(1, len(kinds), squeeze=False)[0]
    models = list(dict.fromkeys(table["model"]))
    width = 0.8 / max(1, len(models))
    for ax, kind in zip(axes, kinds, strict=True):
        part = table[table["features"] == kind]
        names = list(dict.fromkeys(part["target"]))
        for k, model in enumerate(models):
            rows = part[part["model"] == model].set_index("target").reindex(names)
            x = np.arange(len(names)) + (k - (len(models) - 1) / 2) * width
            ax.bar(x, rows["r2"], width, color=f"C{k}", label=model)
            ax.errorbar(x, rows["r2"], yerr=[rows["r2"] - rows["lo"], rows["hi"] - rows["r2"]],
                        fmt="none", ecolor="black", lw=0.8)
        ax.set_xticks(range(len(names)), [n.replace("_", " ") for n in names], rotation=30,
                      ha="right", fontsize=8)
        ax.set_ylim(min(0.0, float(np.nanmin(part["lo"]))) if part["lo"].notna().any() else 0,
                    1.0)
        ax.set_title(kind.replace("_", " "), fontsize=9)
        ax.set_ylabel("held-out R² (episode-grouped)")
        ax.axhline(0, color="grey", lw=0.5)
    axes[0].legend(fontsize=7)
    return fig
