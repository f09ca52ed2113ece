"""Failure forecast: can a policy's own features tell, while it runs, that the rollout is about
to fail, and how early? The fixture forecast's metric table and ROC curves per detector and
arm (`tap forecast evaluate` wrote them; `tap forecast report` prints the same table)."""

from __future__ import annotations

import streamlit as st

from tap_core.plotting import figure_bytes
from tap_core.views import forecast as views
from workbench.ui import shows_errors

SPLITS = {"unseen_task": "unseen task (each task held out in turn)",
          "within_task": "within task (5 folds by task and outcome)",
          "unseen_scenario": "unseen scenario (trained on the standard scenario, tested under "
                             "each perturbation)"}
CATEGORIES = ("all", "execution", "semantic", "unclear")
RATES = ("ROC-AUC", "per-task ROC-AUC", "PR-AUC", "TPR", "TNR", "balanced acc.",
         "detection time", "false alarms")

st.title("Failure forecast")
st.caption("Detectors score every step of a rollout from the policy's own features; an alarm "
           "fires where the score passes a conformal threshold fitted on held-out successes "
           "(SAFE's protocol: the episode score is the max up to the task's shortest success). "
           "The Failure labelling page shows each episode's curve under its replay.")


@st.cache_data(show_spinner=False, max_entries=16)
def roc_png(split: str, category: str) -> bytes:
    """The ROC curves of one split and failure category, as PNG."""
    return figure_bytes(views.roc_figure(views.roc_points(split, category)), "png", dpi=110)


with shows_errors():
    run = views.run_info()
    st.caption(f"From `{run['command']}` (seed {run['seed']}): {run['episodes']} episodes of "
               f"{' and '.join(run['arms'])}; {run['skipped']} of the store's were not "
               "scored (the expert's, policy specs', imports).")
    a, b, c = st.columns(3)
    split = a.selectbox("Split", run["splits"], format_func=lambda s: SPLITS.get(s, s))
    by = b.radio("Failures split by", list(views.BY), horizontal=True)
    alpha = c.selectbox("Conformal α (the false-alarm rate it bounds)", run["alphas"],
                        index=len(run["alphas"]) - 1)
    st.dataframe(views.metric_view(split, by, alpha), hide_index=True, column_config={
        **{col: st.column_config.NumberColumn(format="%.2f") for col in RATES},
        "median lead (s)": st.column_config.NumberColumn(format="%.1f")})
    category = st.selectbox("ROC curves of the failures", CATEGORIES)
    st.image(roc_png(split, category),
             caption=f"ROC per detector and arm, {category} failures against the successes, "
                     f"{SPLITS.get(split, split)}; dotted: chance.")
