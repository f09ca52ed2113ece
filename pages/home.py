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
if stores:
    st.write("\n".join(f"- `{p.relative_to(root)}`" for p in stores))
else:
    st.info("No results yet. Evaluate a checkpoint with `tap evaluate`.")
