"""What the labels say: the reference label per episode (adjudicated, or what all annotators
agree on), execution vs semantic shares per model and scenario beside the paper's 25/75,
inter-annotator agreement (Cohen's kappa for two annotators, Fleiss' kappa for more), how often
the automatic suggestions agree with people, and the disagreements left to adjudicate."""

from __future__ import annotations

import itertools
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from tap_core.store import LabelStore
from tap_core.taxonomy import PAPER_SHARES

EPISODE_COLUMNS = ["episode_id", "model", "task", "scenario", "source", "success"]
LABEL_COLUMNS = ["annotator", "role", "category", "subtype", "onset_frame", "note", "created_at",
                 "suggestion_shown"]


def current_table(store: LabelStore) -> pd.DataFrame:
    """One row per current label (episode, annotator, role) joined with its episode's fields."""
    eps = {e["id"]: e for e in store.episodes()}
    rows = []
    for lab in store.labels():
        ep = eps[lab.episode_id]
        rows.append(
            {
                "episode_id": lab.episode_id,
                **{k: ep[k] for k in EPISODE_COLUMNS[1:]},
                **{k: getattr(lab, k) for k in LABEL_COLUMNS},
                "uid": lab.uid,
            }
        )
    return pd.DataFrame(rows, columns=EPISODE_COLUMNS + LABEL_COLUMNS + ["uid"])


def reference_labels(table: pd.DataFrame) -> pd.DataFrame:
    """Per labelled episode the label analyses use: the adjudicated one, else the annotators'
    label when they all agree on the category (subtype kept if they agree on it too); episodes
    whose annotators disagree and that are not adjudicated are left out."""
    out = []
    for ep_id, group in table.groupby("episode_id", sort=True):
        adj = group[group.role == "adjudicator"]
        first = group.iloc[0]
        if len(adj):
            row = adj.iloc[-1]  # rows come in the store's order: the last is current
            cat, sub, how = row.category, row.subtype, "adjudicated"
        else:
            ann = group[group.role == "annotator"]
            if ann.category.nunique() != 1:
                continue
            cat = ann.category.iloc[0]
            sub = ann.subtype.iloc[0] if ann.subtype.nunique(dropna=False) == 1 else None
            how = "agreed" if len(ann) > 1 else "single"
        out.append(
            {
                "episode_id": ep_id,
                "model": first.model,
                "task": first.task,
                "scenario": first.scenario,
                "category": cat,
                "subtype": sub,
                "basis": how,
            }
        )
    cols = ["episode_id", "model", "task", "scenario", "category", "subtype", "basis"]
    return pd.DataFrame(out, columns=cols)


def disagreements(table: pd.DataFrame, level: str = "subtype") -> pd.DataFrame:
    """Episodes whose annotators' current labels differ and that are not adjudicated yet."""
    rows = []
    for ep_id, group in table.groupby("episode_id", sort=True):
        if (group.role == "adjudicator").any():
            continue
        ann = group[group.role == "annotator"]
        keys = ann.category if level == "category" else ann.category + "/" + ann.subtype.fillna("")
        if ann.annotator.nunique() > 1 and keys.nunique() > 1:
            labels = "; ".join(
                f"{a}: {k.rstrip('/')}" for a, k in zip(ann.annotator, keys, strict=True)
            )
            rows.append(
                {
                    "episode_id": ep_id,
                    "model": ann.model.iloc[0],
                    "task": ann.task.iloc[0],
                    "scenario": ann.scenario.iloc[0],
                    "labels": labels,
                }
            )
    return pd.DataFrame(rows, columns=["episode_id", "model", "task", "scenario", "labels"])


@dataclass
class Agreement:
    """Inter-annotator agreement over the episodes labelled by the compared annotators."""

    method: str | None  # "cohen", "fleiss" or None (fewer than two annotators)
    kappa: float | None  # None when undefined (no overlap, or one category only)
    n_episodes: int
    annotators: list[str]
    pairwise: dict[str, float | None] = field(default_factory=dict)  # "a vs b" -> Cohen's kappa
    reason: str = ""  # why kappa is None


def _cohen(a: list[str], b: list[str]) -> float | None:
    from sklearn.metrics import cohen_kappa_score  # heavy: sklearn

    if not a or (len(set(a)) == 1 and set(a) == set(b)):
        return None  # undefined: chance agreement is 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        value = float(cohen_kappa_score(a, b))
    return None if math.isnan(value) else value


def _key(table: pd.DataFrame, level: str) -> pd.Series:
    if level == "category":
        return table.category
    return table.category + "/" + table.subtype.fillna("")


def agreement(table: pd.DataFrame, level: str = "category") -> Agreement:
    """Cohen's kappa (scikit-learn) for two annotators, Fleiss' kappa (statsmodels) for more,
    over the episodes every compared annotator labelled; pairwise Cohen's kappa as well."""
    ann = table[table.role == "annotator"].assign(key=lambda t: _key(t, level))
    wide = ann.pivot_table(index="episode_id", columns="annotator", values="key", aggfunc="last")
    names = sorted(wide.columns)
    if len(names) < 2:
        return Agreement(None, None, 0, names, reason="needs labels from two annotators")
    pairwise = {}
    for x, y in itertools.combinations(names, 2):
        both = wide[[x, y]].dropna()
        pairwise[f"{x} vs {y}"] = _cohen(list(both[x]), list(both[y]))
    full = wide[names].dropna()
    if len(names) == 2:
        kappa, method = pairwise[f"{names[0]} vs {names[1]}"], "cohen"
    else:
        kappa, method = _fleiss(full), "fleiss"
    reason = (
        ""
        if kappa is not None
        else ("no episode labelled by all of them" if full.empty else "only one category used")
    )
    return Agreement(method, kappa, len(full), names, pairwise, reason)


def _fleiss(full: pd.DataFrame) -> float | None:
    from statsmodels.stats.inter_rater import aggregate_raters, fleiss_kappa  # heavy: statsmodels

    if full.empty:
        return None
    codes = pd.factorize(full.to_numpy().ravel())[0].reshape(full.shape)
    counts, _ = aggregate_raters(codes)
    if counts.shape[1] < 2:
        return None
    with np.errstate(invalid="ignore", divide="ignore"):
        value = float(fleiss_kappa(counts, method="fleiss"))
    return None if math.isnan(value) else value


def suggestion_agreement(store: LabelStore, level: str = "category") -> Agreement:
    """Cohen's kappa between the automatic suggestions and the reference human labels made
    blind: only labels saved with the suggestion off screen (`suggestion_shown` False) count,
    since a label made beside the suggestion is not independent of it."""
    table = current_table(store)
    ref = reference_labels(table[table["suggestion_shown"].eq(False)]).set_index("episode_id")
    sugg, human = [], []
    for ep in store.episodes():
        s = ep.get("suggestion")
        if not s or ep["id"] not in ref.index:
            continue
        r = ref.loc[ep["id"]]
        if level == "category":
            sugg.append(s.get("category"))
            human.append(r.category)
        else:
            sugg.append(f"{s.get('category')}/{s.get('subtype') or ''}")
            human.append(f"{r.category}/{r.subtype or ''}")
    kappa = _cohen(sugg, human)
    reason = (
        ""
        if kappa is not None
        else ("no episode with a suggestion has a blind label (saved with the suggestion "
              "hidden)" if not sugg else "only one category used")
    )
    return Agreement("cohen", kappa, len(sugg), ["suggestion", "human"], {}, reason)


def shares(reference: pd.DataFrame, by: tuple[str, ...] = ("model", "scenario")) -> pd.DataFrame:
    """Counts and shares of execution vs semantic failures per group (shares over execution +
    semantic, as in the paper; unclear is counted but not in the share)."""
    cols = [*by, "execution", "semantic", "unclear", "execution_share", "semantic_share"]
    if reference.empty:
        return pd.DataFrame(columns=cols)
    counts = (
        reference.groupby([*by, "category"])
        .size()
        .unstack("category", fill_value=0)
        .reindex(columns=["execution", "semantic", "unclear"], fill_value=0)
        .reset_index()
    )
    decided = (counts.execution + counts.semantic).replace(0, np.nan)
    counts["execution_share"] = counts.execution / decided
    counts["semantic_share"] = counts.semantic / decided
    return counts[cols]


def shares_figure(share_table: pd.DataFrame, by: tuple[str, ...] = ("model", "scenario")) -> Figure:
    """Seaborn bar chart of execution vs semantic shares per group, the paper's 25/75 first;
    each bar is annotated with its count. A group labelled only "unclear" has no share: it is
    named below the axis instead of drawn."""
    import seaborn as sns  # heavy: seaborn

    rows = [
        {"group": "paper (TAP)", "category": c, "share": s, "n": None}
        for c, s in PAPER_SHARES.items()
    ]
    undecided = []
    for _, r in share_table.iterrows():
        group = " / ".join(str(r[k]) or "-" for k in by)
        if pd.isna(r["execution_share"]):
            undecided.append(group)
            continue
        for c in ("execution", "semantic"):
            rows.append({"group": group, "category": c, "share": r[f"{c}_share"], "n": r[c]})
    df = pd.DataFrame(rows)
    fig = Figure(figsize=(max(4.0, 1.2 + 1.1 * df.group.nunique()), 3.2), layout="constrained")
    ax = fig.add_subplot()
    sns.barplot(
        df,
        x="group",
        y="share",
        hue="category",
        ax=ax,
        palette={"execution": "#d95f02", "semantic": "#1b9e77"},
    )
    for container, cat in zip(ax.containers, ("execution", "semantic"), strict=False):
        ns = df[df.category == cat].n.tolist()
        ax.bar_label(
            container, labels=["" if pd.isna(n) else f"n={int(n)}" for n in ns], fontsize=7
        )
    sns.move_legend(ax, "upper left", bbox_to_anchor=(1.0, 1.0), title=None, frameon=False)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("share of failures")
    ax.set_xlabel(f"not shown, only unclear labels: {', '.join(undecided)}" if undecided else "",
                  fontsize=7)
    ax.tick_params(axis="x", labelrotation=20, labelsize=8)
    return fig


def _resampled_kappas(pairs: pd.DataFrame, episodes: np.ndarray, resamples: int,
                      rng: np.random.Generator) -> list[float]:
    """Cohen's kappa of (key_me, key_other) pairs over `resamples` resamples of whole episodes,
    from a confusion matrix per draw (the page draws this on every run: no DataFrame per draw)."""
    codes, uniques = pd.factorize(pd.concat([pairs.key_me, pairs.key_other], ignore_index=True))
    me, other, k = codes[:len(pairs)], codes[len(pairs):], len(uniques)
    rows = [np.flatnonzero(pairs.episode_id.to_numpy() == e) for e in episodes]
    draws = []
    for _ in range(resamples):
        idx = np.concatenate([rows[i] for i in rng.choice(len(episodes), len(episodes))])
        confusion = np.zeros((k, k))
        np.add.at(confusion, (me[idx], other[idx]), 1)
        n = confusion.sum()
        agree = np.trace(confusion) / n
        chance = float(confusion.sum(1) @ confusion.sum(0)) / n**2
        if chance < 1:  # undefined when both use one and the same category
            draws.append((agree - chance) / (1 - chance))
    return draws


QUALITY_COLUMNS = ["annotator", "gold_n", "gold_correct", "gold_accuracy", "gold_lo", "gold_hi",
                   "kappa_n", "kappa", "kappa_lo", "kappa_hi"]


def annotator_quality(table: pd.DataFrame, level: str = "category", resamples: int = 1000,
                      seed: int = 0) -> pd.DataFrame:
    """Per annotator: accuracy on the gold episodes (their label against the gold one an admin
    fixed; Wilson 95% interval), and Cohen's kappa against the other annotators (every pair of
    their label and another's on one episode; a 95% interval from resampling episodes)."""
    from statsmodels.stats.proportion import proportion_confint  # heavy: statsmodels

    ann = table[table.role == "annotator"].assign(key=lambda t: _key(t, level))
    gold = table[table.role == "gold"].assign(key=lambda t: _key(t, level))
    gold_key = gold.groupby("episode_id").key.last()
    rng = np.random.default_rng(seed)
    rows = []
    for name, mine in ann.groupby("annotator", sort=True):
        on_gold = mine[mine.episode_id.isin(gold_key.index)]
        correct = int((on_gold.key.to_numpy() == gold_key[on_gold.episode_id].to_numpy()).sum())
        n = len(on_gold)
        lo, hi = (proportion_confint(correct, n, method="wilson") if n else (np.nan, np.nan))
        pairs = mine[["episode_id", "key"]].merge(
            ann[ann.annotator != name][["episode_id", "key"]], on="episode_id",
            suffixes=("_me", "_other"))
        kappa = _cohen(list(pairs.key_me), list(pairs.key_other)) if len(pairs) else None
        k_lo = k_hi = np.nan
        episodes = pairs.episode_id.unique()
        if kappa is not None and len(episodes) > 1:
            draws = _resampled_kappas(pairs, episodes, resamples, rng)
            if draws:
                k_lo, k_hi = np.percentile(draws, [2.5, 97.5])
        rows.append({"annotator": name, "gold_n": n, "gold_correct": correct,
                     "gold_accuracy": correct / n if n else np.nan, "gold_lo": lo,
                     "gold_hi": hi, "kappa_n": int(len(episodes)),
                     "kappa": np.nan if kappa is None else kappa, "kappa_lo": k_lo,
                     "kappa_hi": k_hi})
    return pd.DataFrame(rows, columns=QUALITY_COLUMNS)
