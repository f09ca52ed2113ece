"""What the pages show of the failure forecast (issue 43), computed from the files `tap forecast
evaluate` wrote (fixtures/forecast/: the per-episode table, the held-out score curves with
their conformal thresholds, the metric tables, run.json): one episode's score over time with
its thresholds, alarms and cutoff, or in one line why there is none; the labelling queue in
forecast order; the metric table in words and the ROC curves per detector and arm."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from sklearn.metrics import roc_curve

from tap_core.errors import AnalysisError
from tap_core.forecast.protocol import alarm_column
from tap_core.forecast.tables import METRIC_FILES
from tap_core.workspace import FIXTURES

FORECAST_DIR = FIXTURES / "forecast"
DETECTOR = "mlp"  # the detector the replay and the queue read (its curves are stored)
SPLIT = "unseen_task"  # held-out tasks: each episode scored by a detector that never saw it
ORDERS = ("queue", "forecast")  # the labelling queue's orders
BY = METRIC_FILES  # what the metric table can be split by, and the file of each


@lru_cache(maxsize=4)
def _episodes(folder: str) -> pd.DataFrame:
    path = Path(folder) / "episodes.csv.gz"
    try:
        return pd.read_csv(path)
    except OSError as err:
        raise AnalysisError(f"no forecast table at {path}: run `tap forecast evaluate`") from err


@lru_cache(maxsize=4)
def _curves(folder: str) -> dict[str, np.ndarray]:
    path = Path(folder) / "curves.npz"
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k].astype(np.float32) for k in data.files}
    except (OSError, ValueError) as err:
        raise AnalysisError(f"no forecast curves at {path}: run `tap forecast evaluate`") from err


def run_info(folder: Path = FORECAST_DIR) -> dict[str, Any]:
    """run.json of the forecast: the command, seed, alphas, arms and counts."""
    try:
        return json.loads((Path(folder) / "run.json").read_text())
    except (OSError, ValueError) as err:
        raise AnalysisError(f"no forecast run at {folder}: run `tap forecast evaluate`") from err


@dataclass
class EpisodeForecast:
    """One episode's held-out forecast: step scores, a threshold per alpha, alarms."""

    detector: str
    arm: str
    score: np.ndarray
    thresholds: dict[float, np.ndarray]
    alarms: dict[float, int | None]  # first step above the threshold, within the cutoff
    cutoff: int  # SAFE's horizon: the task's shortest successful episode


def episode_forecast(episode: dict[str, Any], folder: Path = FORECAST_DIR,
                     detector: str = DETECTOR) -> EpisodeForecast | str:
    """The stored held-out forecast of `episode`, or why there is none, in one line."""
    if episode.get("source") == "import":
        return "No forecast: an imported video has no policy features to score."
    table = _episodes(str(folder))
    mine = table[(table["split"] == SPLIT) & (table["detector"] == detector)]
    arms = sorted(mine["model"].unique())
    if episode.get("model") not in arms:
        return (f"No forecast: the fixture detector ({detector}) reads the features of "
                f"{' and '.join(arms)}, not of {episode.get('model') or 'this policy'}.")
    row = mine[mine["uid"] == episode.get("uid")]
    curve = _curves(str(folder)).get(f"{SPLIT}/{detector}/{episode.get('uid')}")
    if row.empty or curve is None:
        return ("No forecast: this episode was not among the fixture forecast's scored "
                "episodes (`tap forecast evaluate` scores a store's native-policy rollouts).")
    r = row.iloc[0]
    alphas = [float(a) for a in run_info(folder)["alphas"]]
    return EpisodeForecast(detector, str(r["model"]), curve[:, 0],
                           {a: curve[:, 1 + i] for i, a in enumerate(alphas)},
                           {a: None if pd.isna(r[alarm_column(a)]) else int(r[alarm_column(a)])
                            for a in alphas}, int(r["cutoff"]))


def forecast_onset(visible_onset: int | None, episode: dict[str, Any],
                   blind: bool) -> tuple[int | None, str]:
    """The onset the forecast chart marks and whose it is: a person's visible one, else the
    suggestion's (never while blind: the suggestion is hidden then)."""
    if visible_onset is not None:
        return visible_onset, "labelled onset"
    sugg = episode.get("suggestion") or {}
    if not blind and sugg.get("onset_frame") is not None:
        return int(sugg["onset_frame"]), "suggested onset"
    return None, ""


def forecast_figure(fc: EpisodeForecast, onset: int | None = None,
                    onset_label: str = "") -> Figure:
    """The score over time, each alpha's conformal threshold (the alarm region above it
    shaded), the first alarms, the cutoff and the onset."""
    fig = Figure(figsize=(7.0, 2.4), layout="constrained")
    ax = fig.add_subplot()
    steps = np.arange(len(fc.score))
    ax.plot(steps, fc.score, color="black", lw=1.6, label=f"{fc.detector} score")
    top = max(float(np.max(fc.score)), *(float(np.max(t)) for t in fc.thresholds.values()))
    for (a, thr), colour in zip(sorted(fc.thresholds.items()), ("tab:red", "tab:orange"),
                                strict=False):
        ax.plot(steps, thr, color=colour, lw=1, ls="--", label=f"threshold α={a:g}")
        ax.fill_between(steps, thr, top * 1.05 + 1e-6, color=colour, alpha=0.08)
        if fc.alarms.get(a) is not None:
            ax.axvline(fc.alarms[a], color=colour, lw=1.2, label=f"alarm α={a:g}")
    if fc.cutoff < len(fc.score):
        ax.axvspan(fc.cutoff, len(fc.score) - 1, color="grey", alpha=0.12, label="after cutoff")
    if onset is not None:
        ax.axvline(onset, color="tab:blue", lw=1.6, ls=":", label=onset_label or "onset")
    ax.set(xlabel="step", ylabel="failure score", xlim=(0, max(1, len(fc.score) - 1)))
    ax.legend(fontsize=7, ncol=3, loc="upper left", frameon=False)
    return fig


def forecast_caption(fc: EpisodeForecast, onset: int | None, onset_label: str) -> str:
    """The chart in words: which detector, the alarms and their lead before the onset."""
    parts = []
    for a, alarm in sorted(fc.alarms.items()):
        if alarm is None:
            parts.append(f"α={a:g}: no alarm")
        elif onset is None:
            parts.append(f"α={a:g}: alarm at step {alarm}")
        else:
            parts.append(f"α={a:g}: alarm at step {alarm}, {onset - alarm:+d} steps before "
                         f"the {onset_label}")
    return (f"Forecast of the {fc.detector} detector for {fc.arm}, scored with this task held "
            f"out ({SPLIT}); the episode score is the max up to step {fc.cutoff}. "
            + "; ".join(parts) + ".")


def order_by_forecast(listed: pd.DataFrame, store: Any, folder: Path = FORECAST_DIR,
                      detector: str = DETECTOR) -> pd.DataFrame:
    """The queue (`failure_queue`'s table) with the highest forecast scores first; episodes
    without one keep their order after them."""
    uids = {int(e["id"]): e.get("uid") for e in store.episodes(failures_only=True)}
    table = _episodes(str(folder))
    mine = table[(table["split"] == SPLIT) & (table["detector"] == detector)]
    score = dict(zip(mine["uid"], mine["score"], strict=True))
    keyed = listed.assign(_score=listed["id"].map(lambda i: score.get(uids.get(int(i)))))
    keyed = keyed.sort_values("_score", ascending=False, na_position="last", kind="stable")
    return keyed.drop(columns="_score").reset_index(drop=True)


def metric_view(split: str, by: str = "category", alpha: float = 0.1,
                folder: Path = FORECAST_DIR) -> pd.DataFrame:
    """The metric table of `tap forecast report` for `split`, at one alpha, in words."""
    if by not in BY:
        raise AnalysisError(f"forecast metrics are split by {' or '.join(BY)}, not {by!r}")
    path = Path(folder) / BY[by]
    try:
        m = pd.read_csv(path)
    except OSError as err:
        raise AnalysisError(f"no forecast metrics at {path}: run `tap forecast evaluate`"
                            ) from err
    m = m[m["split"] == split]
    t = f"@{alpha:g}"
    return pd.DataFrame({
        "detector": m["detector"], "arm": m["model"], by: m[by],
        "failures": m["n_failure"], "successes": m["n_success"],
        "ROC-AUC": m["roc_auc"], "95% CI": [f"[{lo:.2f}, {hi:.2f}]" for lo, hi in
                                           zip(m["roc_lo"], m["roc_hi"], strict=True)],
        "per-task ROC-AUC": m["task_roc_auc"], "PR-AUC": m["pr_auc"],
        "TPR": m["tpr" + t], "TNR": m["tnr" + t], "balanced acc.": m["balanced_accuracy" + t],
        "detection time": m["detection_time" + t], "false alarms": m["far" + t],
        "median lead (s)": m["lead_s" + t]}).reset_index(drop=True)


def roc_points(split: str, category: str = "all", folder: Path = FORECAST_DIR
               ) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
    """Per (detector, arm): the ROC curve (false-positive, true-positive rates) of the
    episode scores, failures of `category` ("all" for every one) against the successes."""
    table = _episodes(str(folder))
    out = {}
    for (det, arm), g in table[table["split"] == split].groupby(["detector", "model"]):
        ok = g["success"].astype(bool)
        fail = ~ok if category == "all" else (~ok & (g["category"] == category))
        rows = g[ok | fail]
        if fail.any() and ok.any():
            fpr, tpr, _ = roc_curve(~rows["success"].astype(bool), rows["score"])
            out[str(det), str(arm)] = (fpr, tpr)
    return out


def roc_figure(points: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]) -> Figure:
    """The ROC curves, one panel per arm, a line per detector, with the chance diagonal."""
    arms = sorted({arm for _, arm in points})
    fig = Figure(figsize=(4.2 * max(1, len(arms)), 3.6), layout="constrained")
    for i, arm in enumerate(arms):
        ax = fig.add_subplot(1, len(arms), i + 1)
        for (det, a), (fpr, tpr) in sorted(points.items()):
            if a == arm:
                ax.plot(fpr, tpr, lw=1.4, label=f"{det} (AUC {np.trapezoid(tpr, fpr):.2f})")
        ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":")
        ax.set(title=arm, xlabel="false-positive rate", ylabel="true-positive rate",
               xlim=(0, 1), ylim=(0, 1.01), aspect="equal")
        ax.legend(fontsize=7, loc="lower right")
    return fig
