"""Home: what the workspace holds."""

import streamlit as st

from tap_core import inventory
from tap_core.workspace import workspace_dir

st.title("TAP Workbench")
st.caption(
    "Look inside two-stage TAP policies: Stage 1 learns how to move from unlabeled play "
    "(inverse dynamics), Stage 2 learns what to do from a few instructed demos."
)
root = workspace_dir()
st.markdown(f"**Workspace:** `{root}` (set `TAP_WORKSPACE` to use another folder)")

left, right = st.columns(2)
with left:
    st.subheader("Checkpoints")
    ckpts = inventory.checkpoints(root)
    if ckpts.empty:
        st.info("No checkpoints yet. Train one with `tap train` or `tap experiment`.")
    else:
        st.dataframe(ckpts, hide_index=True, width="stretch")
with right:
    st.subheader("Episodes")
    eps = inventory.episodes(root)
    if eps.empty:
        st.info("No episodes yet. Collect some with `tap collect`.")
    else:
        st.dataframe(eps, hide_index=True, width="stretch")

st.subheader("Results stores")
stores = inventory.results_stores(root)
for store in stores:
    summary = inventory.results_summary(store)
    st.markdown(f"`{store.relative_to(root)}`: {int(summary['episodes'].sum())} episodes")
    if not summary.empty:
        st.dataframe(summary, hide_index=True, width="stretch")
if not stores:
    st.info("No results yet. Evaluate a checkpoint with `tap evaluate`.")
