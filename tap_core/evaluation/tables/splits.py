"""Seed splits in the tables: each row's split ("test", "val", or "unsplit" before schema 2),
the rows of one split, and the refusal to pool several silently ("all" pools them on purpose)."""

from __future__ import annotations

import pandas as pd

from tap_core.errors import ConfigError
from tap_core.evaluation.protocol import SPLITS, UNSPLIT_SEED

SPLIT_CHOICES = ("test", "val", "unsplit", "all")  # what a table may show


def split_labels(df: pd.DataFrame) -> pd.Series:
    """Each row's split, "unsplit" for rows without one (a store before schema 2 has none)."""
    if "split" not in df:
        return pd.Series("unsplit", index=df.index, dtype=object)
    return df["split"].astype(object).where(df["split"].notna(), "unsplit")


def select_split(df: pd.DataFrame, split: str | None) -> pd.DataFrame:
    """The rows of `split`; "all" keeps every row and marks them pooled on purpose; None
    leaves `df` as it is (the builders then refuse several splits)."""
    if split is None:
        return df
    if split not in SPLIT_CHOICES:
        raise ConfigError(f"split {split!r} is not one of {', '.join(SPLIT_CHOICES)}")
    if split == "all":
        return df.assign(split="all")
    return df[(split_labels(df) == split).to_numpy()]


def default_split(df: pd.DataFrame) -> str:
    """What a report shows unless told: test if the rows hold any, else all."""
    return "test" if (split_labels(df) == "test").any() else "all"


def split_caption(df: pd.DataFrame, split: str) -> str:
    """One line naming the split a report shows, its seeds and how many rows it holds."""
    counts = split_labels(df).value_counts()
    if split == "all" and len(counts) > 1:
        parts = ", ".join(f"{name} {int(counts[name])}" for name in
                          ("test", "val", "unsplit") if name in counts)
        return f"Split shown: all, the splits pooled ({parts} rows)."
    only = counts.index[0] if split == "all" and len(counts) else split
    seeds = (f"seeds {SPLITS[only].start}-{SPLITS[only].stop - 1}" if only in SPLITS
             else f"seeds from {UNSPLIT_SEED}, on which earlier choices were made")
    named = f"all (every row {only})" if split == "all" else split
    return f"Split shown: {named}: {seeds}; {int(counts.get(only, 0))} rows."


def one_split(df: pd.DataFrame) -> None:
    names = sorted(set(split_labels(df)))
    if len(names) > 1:
        raise ConfigError(f"the rows hold several seed splits ({', '.join(names)}): pick one "
                          f"with split= (one of {', '.join(SPLIT_CHOICES)}; 'all' pools them)")
