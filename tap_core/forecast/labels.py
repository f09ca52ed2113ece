"""What each stored episode's failure was and when it began, for the metrics' splits and lead
times: a person's label where one exists (the adjudicated one, else the annotators' when they
agree on the category; the onset their median), else the automatic suggestion stored with the
episode (tap_core/failures/suggest.py: category, subtype and, for most rules, onset_frame)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from tap_core.failures.agreement import current_table, reference_labels
from tap_core.failures.queue import url_roots
from tap_core.store import LabelStore

COLUMNS = ["episode_id", "category", "subtype", "onset", "label_source", "onset_source"]
SUCCESS = "success"  # the category of a successful episode


def _person_onsets(table: pd.DataFrame) -> dict[int, float]:
    """Per labelled episode: the adjudicator's last onset, else the annotators' median."""
    out = {}
    for ep_id, group in table.groupby("episode_id"):
        adj = group[(group.role == "adjudicator") & group.onset_frame.notna()]
        ann = group[(group.role == "annotator") & group.onset_frame.notna()]
        if len(adj):
            out[int(ep_id)] = float(adj.onset_frame.iloc[-1])
        elif len(ann):
            out[int(ep_id)] = float(np.median(ann.onset_frame.astype(float)))
    return out


def episode_labels(episodes: list[dict[str, Any]], store: Any | None = None) -> pd.DataFrame:
    """One row per episode: category (execution / semantic / unclear, or "success"), subtype,
    onset frame (NaN where none) and where each came from ("person", "suggestion", "")."""
    people, onsets = pd.DataFrame(columns=["episode_id"]), {}
    if store is not None:
        table = current_table(store)
        if len(table):
            people = reference_labels(table).set_index("episode_id")
            onsets = _person_onsets(table)
    rows = []
    for ep in episodes:
        ep_id = int(ep["id"])
        if ep.get("success"):
            rows.append([ep_id, SUCCESS, None, np.nan, "", ""])
            continue
        sugg = ep.get("suggestion") or {}
        if ep_id in people.index:
            cat, sub, source = people.at[ep_id, "category"], people.at[ep_id, "subtype"], "person"
        else:
            cat, sub = sugg.get("category") or "unclear", sugg.get("subtype")
            source = "suggestion" if sugg else ""
        if ep_id in onsets:
            onset, onset_source = onsets[ep_id], "person"
        elif sugg.get("onset_frame") is not None:
            onset, onset_source = float(sugg["onset_frame"]), "suggestion"
        else:
            onset, onset_source = np.nan, ""
        rows.append([ep_id, cat, sub, onset, source, onset_source])
    return pd.DataFrame(rows, columns=COLUMNS)


def store_episodes(url: str) -> tuple[list[dict[str, Any]], pd.DataFrame, list[Path]]:
    """A results store's episodes, their labels (`episode_labels`) and the folders its media
    paths resolve in, read-only."""
    store = LabelStore(url, read_only=True)
    try:
        rows = store.episodes()
        return rows, episode_labels(rows, store), url_roots(url)
    finally:
        store.close()
