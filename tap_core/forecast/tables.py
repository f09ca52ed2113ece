"""The forecast's metric table from the per-episode rows (`protocol.evaluate` joined with
`labels.episode_labels`): per split, detector, arm and failure category (or scenario), the
episodes' ROC-AUC with a bootstrap interval, PR-AUC, and at each alpha TPR / TNR / balanced
accuracy, detection time, the false-alarm rate on the held-out successes with its binomial
interval, and the lead time before the failure's onset; and its Markdown form."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, get_args

import numpy as np
import pandas as pd

from tap_core.evaluation.stats import TRAIN_SEED
from tap_core.evaluation.tables.train_seeds import with_train_seeds
from tap_core.forecast.conformal import ALPHAS
from tap_core.forecast.labels import SUCCESS
from tap_core.forecast.metrics import (
    alarm_rates,
    bootstrap_auc,
    detection_time,
    false_alarms,
    lead_seconds,
    lead_steps,
    pr_auc,
    roc_auc,
    seed_auc,
)
from tap_core.forecast.protocol import alarm_column

ALL = "all"
CATEGORIES = (ALL, "execution", "semantic", "unclear")
By = Literal["category", "subtype", "scenario"]  # what a metric table splits by
BY: tuple[str, ...] = get_args(By)
METRIC_FILES = {"category": "metrics.csv.gz", "subtype": "metrics_subtype.csv.gz",
                "scenario": "metrics_scenario.csv.gz"}  # where `tap forecast evaluate` writes each
FAILURE_SIDE = ("category", "subtype")  # splits of the failures alone, against every success


def _alarmed(rows: pd.DataFrame, alpha: float) -> np.ndarray:
    return rows[alarm_column(alpha)].notna().to_numpy()


def _at_alpha(fail: pd.DataFrame, ok: pd.DataFrame, alpha: float) -> dict[str, float]:
    """The metrics at one alpha's threshold."""
    col, tag = alarm_column(alpha), f"{alpha:g}"
    failed = np.r_[np.ones(len(fail), bool), np.zeros(len(ok), bool)]
    alarmed = np.r_[_alarmed(fail, alpha), _alarmed(ok, alpha)]
    out = {f"{k}@{tag}": v for k, v in alarm_rates(failed, alarmed).items()}
    times = [detection_time(None if pd.isna(a) else int(a), n)
             for a, n in zip(fail[col], fail["length"], strict=True)]
    out[f"detection_time@{tag}"] = float(np.mean(times)) if times else float("nan")
    far = false_alarms(_alarmed(ok, alpha), alpha)
    out |= {f"{k}@{tag}": v for k, v in far.items()}
    leads = np.array([lead_steps(None if pd.isna(a) else int(a), None if pd.isna(o) else o)
                      for a, o in zip(fail[col], fail["onset"], strict=True)], float)
    leads = leads[np.isfinite(leads)]
    out[f"lead_steps@{tag}"] = float(np.median(leads)) if len(leads) else float("nan")
    out[f"lead_s@{tag}"] = lead_seconds(out[f"lead_steps@{tag}"])
    out[f"n_lead@{tag}"] = len(leads)
    out[f"before_onset@{tag}"] = float((leads > 0).mean()) if len(leads) else float("nan")
    return out


def _per_task_auc(fail: pd.DataFrame, ok: pd.DataFrame) -> float:
    """The mean over tasks of the ROC-AUC within each task (tasks with both outcomes): how
    well a detector ranks inside a task, whatever its scale does between tasks."""
    values = []
    for task in sorted(set(fail["task"]) & set(ok["task"])):
        f, o = fail[fail["task"] == task], ok[ok["task"] == task]
        values.append(roc_auc(np.r_[np.ones(len(f)), np.zeros(len(o))],
                              np.r_[f["score"].to_numpy(float), o["score"].to_numpy(float)]))
    return float(np.mean(values)) if values else float("nan")


def _row(fail: pd.DataFrame, ok: pd.DataFrame, n_boot: int, seed: int,
         alphas: Sequence[float]) -> dict[str, float]:
    y = np.r_[np.ones(len(fail), bool), np.zeros(len(ok), bool)]
    s = np.r_[fail["score"].to_numpy(float), ok["score"].to_numpy(float)]
    lo, hi = bootstrap_auc(y, s, n_boot, seed)
    out = {"n_failure": len(fail), "n_success": len(ok), "roc_auc": roc_auc(y, s),
           "roc_lo": lo, "roc_hi": hi, "task_roc_auc": _per_task_auc(fail, ok),
           "pr_auc": pr_auc(y, s)}
    for a in alphas:
        out |= _at_alpha(fail, ok, a)
    return out


def metric_table(table: pd.DataFrame, by: str = "category", n_boot: int = 1000,
                 seed: int = 0, alphas: Sequence[float] = ALPHAS) -> pd.DataFrame:
    """One row per (split, detector, model, `by` value): failures of that category (or all,
    ALL) or subtype against the arm's successes; with `by="scenario"`, both come from the
    scenario."""
    rows = []
    for (split, det, model), group in table.groupby(["split", "detector", "model"], sort=True):
        ok_all = group[group["success"].astype(bool)]
        fail_all = group[~group["success"].astype(bool)]
        if by == "category":
            values = _categories(fail_all)
        elif by == "subtype":
            values = sorted(fail_all["subtype"].dropna().astype(str).unique())
        else:
            values = sorted(group[by].unique())
        for value in values:
            if by in FAILURE_SIDE:
                fail = fail_all if value == ALL else fail_all[fail_all[by] == value]
                ok = ok_all
            else:
                fail, ok = fail_all[fail_all[by] == value], ok_all[ok_all[by] == value]
            rows.append({"split": split, "detector": det, "model": model, by: value,
                         **_row(fail, ok, n_boot, seed, alphas)})
    return pd.DataFrame(rows)


def _fmt(v: float, digits: int = 2) -> str:
    return "–" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.{digits}f}"


def markdown(metrics: pd.DataFrame, by: str = "category",
             alphas: Sequence[float] = ALPHAS) -> str:
    """The metric table as Markdown: one line per (detector, arm, `by`)."""
    head = ["detector", "arm", by, "failures / successes", "ROC-AUC [95% CI]",
            "per-task ROC-AUC", "PR-AUC"]
    for a in alphas:
        head += [f"α={a:g}: TPR / TNR / bal. acc.", f"α={a:g}: det. time",
                 f"α={a:g}: FAR [95% CI]", f"α={a:g}: median lead s (n, before onset)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in metrics.iterrows():
        cells = [r["detector"], r["model"], str(r[by]), f"{r['n_failure']} / {r['n_success']}",
                 f"{_fmt(r['roc_auc'])} [{_fmt(r['roc_lo'])}, {_fmt(r['roc_hi'])}]",
                 _fmt(r["task_roc_auc"]), _fmt(r["pr_auc"])]
        for a in alphas:
            t = f"{a:g}"
            cells += [f"{_fmt(r[f'tpr@{t}'])} / {_fmt(r[f'tnr@{t}'])} / "
                      f"{_fmt(r[f'balanced_accuracy@{t}'])}",
                      _fmt(r[f"detection_time@{t}"]),
                      f"{_fmt(r[f'far@{t}'])} [{_fmt(r[f'far_lo@{t}'])}, "
                      f"{_fmt(r[f'far_hi@{t}'])}]",
                      f"{_fmt(r[f'lead_s@{t}'], 1)} ({int(r[f'n_lead@{t}'])}, "
                      f"{_fmt(r[f'before_onset@{t}'])})"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _categories(fail: pd.DataFrame) -> list[str]:
    return [c for c in CATEGORIES if c == ALL or (fail["category"] == c).any()]


def _by_seed(fail: pd.DataFrame, ok: pd.DataFrame, versus: pd.DataFrame | None
             ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """Per training seed: the outcome labels, the scores and, with `versus` (the other
    detector's rows of the same arm), its scores on the same episodes."""
    groups = []
    for s in sorted(set(fail[TRAIN_SEED]) | set(ok[TRAIN_SEED]), key=str):
        f, o = fail[fail[TRAIN_SEED] == s], ok[ok[TRAIN_SEED] == s]
        rows = pd.concat([f, o])
        y = np.r_[np.ones(len(f), bool), np.zeros(len(o), bool)]
        other = None
        if versus is not None:
            other = rows[["uid"]].merge(versus[["uid", "score"]], on="uid", how="left")
            other = other["score"].to_numpy(float)
            if np.isnan(other).any():
                other = np.full(len(rows), np.nan)  # the other detector skipped a fold here
        groups.append((y, rows["score"].to_numpy(float), other))
    return groups


def seed_table(table: pd.DataFrame, versus: str | None = "elapsed_time", n_boot: int = 1000,
               seed: int = 0, alphas: Sequence[float] = ALPHAS) -> pd.DataFrame:
    """Over training seeds (models named `<arm>@seed<N>`; an untagged one counts as a seed of
    its arm): per (split, detector, arm, failure category), the across-seed mean ROC-AUC with
    its hierarchical interval (`metrics.seed_auc`), the per-seed values, the paired
    difference to `versus` on the same episodes, and at each alpha the alarms pooled over the
    seeds: TPR, the false-alarm rate on the held-out successes with its Clopper-Pearson
    interval, and the median lead before the onset."""
    table = with_train_seeds(table)
    rows = []
    for (split, det, model), group in table.groupby(["split", "detector", "model"], sort=True):
        other = None
        if versus and det != versus:
            other = table[(table.split == split) & (table.detector == versus)
                          & (table.model == model)]
        ok = group[group["success"].astype(bool)]
        fail_all = group[~group["success"].astype(bool)]
        for category in _categories(fail_all):
            fail = fail_all if category == ALL else fail_all[fail_all["category"] == category]
            mean, lo, hi, per_seed = seed_auc(_by_seed(fail, ok, None), n_boot, seed)
            row = {"split": split, "detector": det, "model": model, "category": category,
                   "seeds": group[TRAIN_SEED].nunique(), "n_failure": len(fail),
                   "n_success": len(ok), "roc_auc": mean, "roc_lo": lo, "roc_hi": hi,
                   "per_seed": " / ".join(_fmt(v) for v in per_seed)}
            if other is not None and len(other):
                d, dlo, dhi, _ = seed_auc(_by_seed(fail, ok, other), n_boot, seed)
                row |= {"versus": versus, "delta": d, "delta_lo": dlo, "delta_hi": dhi}
            for a in alphas:
                row |= _at_alpha(fail, ok, a)
            rows.append(row)
    return pd.DataFrame(rows)


def seed_markdown(metrics: pd.DataFrame, alphas: Sequence[float] = ALPHAS) -> str:
    """`seed_table` as Markdown: one line per (detector, arm, failure category)."""
    head = ["detector", "arm", "category", "seeds", "failures / successes",
            "ROC-AUC, mean over seeds [95% CI]", "per seed", "Δ ROC-AUC [95% CI]"]
    for a in alphas:
        head += [f"α={a:g}: TPR", f"α={a:g}: FAR [95% CI]", f"α={a:g}: median lead s (n)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in metrics.iterrows():
        delta = "–"
        if isinstance(r.get("versus"), str):
            delta = (f"{r['delta']:+.2f} [{r['delta_lo']:+.2f}, {r['delta_hi']:+.2f}] "
                     f"vs {r['versus']}")
        cells = [r["detector"], r["model"], r["category"], str(int(r["seeds"])),
                 f"{int(r['n_failure'])} / {int(r['n_success'])}",
                 f"{_fmt(r['roc_auc'])} [{_fmt(r['roc_lo'])}, {_fmt(r['roc_hi'])}]",
                 r["per_seed"], delta]
        for a in alphas:
            t = f"{a:g}"
            cells += [_fmt(r[f"tpr@{t}"]),
                      f"{_fmt(r[f'far@{t}'])} [{_fmt(r[f'far_lo@{t}'])}, "
                      f"{_fmt(r[f'far_hi@{t}'])}]",
                      f"{_fmt(r[f'lead_s@{t}'], 1)} ({int(r[f'n_lead@{t}'])})"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def success_rows(table: pd.DataFrame) -> pd.DataFrame:
    """The rows of successful episodes (their category is SUCCESS)."""
    return table[table["category"] == SUCCESS]
