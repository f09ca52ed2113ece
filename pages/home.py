"""Home: what the workspace holds."""

import streamlit as st

from tap_core import inventory
from tap_core.data.lerobot import import_lerobot
from tap_core.errors import TapError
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

lerobot = inventory.lerobot_datasets(root)
if lerobot:
    st.subheader("LeRobot datasets to import")
    st.caption("LeRobot v3.0 folders found in the workspace. Importing one writes its episodes to "
               "`datasets/<name>`, where training, the Attention page and the failure queue "
               "read them (the task string becomes the instruction).")
    for folder in lerobot:
        rel = folder.relative_to(root)
        if st.button(f"Import `{rel}`", key=f"import:{rel}"):
            with st.spinner(f"Importing {rel} ..."):
                try:
                    written = import_lerobot(folder, root / "datasets" / folder.name)
                except TapError as err:
                    st.error(str(err))
                else:
                    st.success(f"Imported {len(written)} episodes into `datasets/{folder.name}`.")

st.subheader("Results stores")
stores = inventory.results_stores(root)
for store in stores:
    summary = inventory.results_summary(store)
    st.markdown(f"`{store.relative_to(root)}`: {int(summary['episodes'].sum())} episodes")
    if not summary.empty:
        st.dataframe(summary, hide_index=True, width="stretch")
if not stores:
    st.info("No results yet. Evaluate a checkpoint with `tap evaluate`.")
