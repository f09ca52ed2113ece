"""The automatic failure suggestions over the policies' failures (the scripted expert's left
out): counts by model and subtype, and the execution / semantic shares as Markdown."""

from __future__ import annotations

import pandas as pd

from tap_core.evaluation.protocol import EXPERT
from tap_core.evaluation.tables.train_seeds import has_train_seeds, with_train_seeds
from tap_core.failures.agreement import shares


def policy_failures(df: pd.DataFrame) -> pd.DataFrame:
    """The failed episodes of the policies (the scripted expert's left out)."""
    return df[~df["success"].astype(bool) & (df["model"] != EXPERT)]


def failure_split(df: pd.DataFrame) -> str:
    """Automatic suggestions over the failures, by model (the paper: ~25% execution)."""
    fails = policy_failures(df)
    if fails.empty:
        return "No failures."
    table = pd.crosstab(fails["model"], fails["suggestion_category"].fillna("none"))
    return table.to_string()


def failure_subtypes(df: pd.DataFrame) -> str:
    """The automatic suggestions' subtypes over the policies' failures, one column per arm
    (its training seeds together), rows by category then subtype."""
    if has_train_seeds(df):
        df = with_train_seeds(df)
    fails = policy_failures(df)
    if fails.empty:
        return "No failures."
    category = fails["suggestion_category"].fillna("unclear").rename("category")
    subtype = fails["suggestion_subtype"].fillna("-").rename("subtype")
    return pd.crosstab([category, subtype], fails["model"]).to_string()



def suggestion_shares_markdown(df: pd.DataFrame) -> str:
    """Counts per model and the execution / semantic shares of the automatic suggestions over
    the policies' failures, with `shares()` of the Failure labelling page (unclear is counted
    but left out of the shares, as the paper's split is over execution + semantic). Rows of
    several training seeds count by arm, over all its seeds."""
    if has_train_seeds(df):
        df = with_train_seeds(df)
    fails = policy_failures(df)
    if fails.empty:
        return "No policy failures: nothing for the suggestions to split."
    ref = fails.assign(category=fails["suggestion_category"].fillna("unclear"), all="all")
    table = pd.concat([shares(ref, by=("model",)),
                       shares(ref, by=("all",)).rename(columns={"all": "model"})])
    lines = ["| model | execution | semantic | unclear | execution share | semantic share |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r.model} | {r.execution} | {r.semantic} | {r.unclear} | "
              f"{r.execution_share:.0%} | {r.semantic_share:.0%} |" for r in table.itertuples()]
    total = table.iloc[-1]
    lines += ["", f"The automatic suggestions put {total.execution_share:.0%} of the "
              f"{total.execution + total.semantic} decided policy failures in execution and "
              f"{total.semantic_share:.0%} in semantic ({total.unclear} of {len(fails)} are "
              "unclear and left out, as the workbench's shares do; the paper's hand labels: "
              "about 25% / 75%). These are suggestions from the simulator's state, not human "
              "labels: label them on the Failure labelling page."]
    return "\n".join(lines)
