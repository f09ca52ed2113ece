"""Home: what the workspace holds."""

from pathlib import Path

import streamlit as st

from tap_core import intake, inventory
from tap_core.data.lerobot import unpack_dataset_zip
from tap_core.workspace import resolve_in_workspace, workspace_dir
from workbench.ui import plural, shows_errors

st.title("TAP Workbench")
st.caption(
    "Look inside two-stage TAP policies: Stage 1 learns how to move from unlabeled play "
    "(inverse dynamics), Stage 2 learns what to do from a few instructed demos."
)
root = workspace_dir()
st.markdown(f"**Workspace:** `{root}` (set `TAP_WORKSPACE` to use another folder)")

# one table per row, full width: side by side their last columns were clipped at 1400 px
for title, table, empty in (
        ("Checkpoints", inventory.checkpoints(root),
         "No checkpoints yet. Train one with `tap train` or `tap experiment`."),
        ("Episodes", inventory.episodes(root), "No episodes yet. Collect some with `tap collect`.")):
    st.subheader(title)
    if table.empty:
        st.info(empty)
    else:
        st.dataframe(table, hide_index=True, width="stretch")

st.subheader("LeRobot datasets")
st.caption("Importing a LeRobot v3.0 dataset writes its episodes to `datasets/<name>`, where "
           "training and the Attention page read them (the task string becomes the "
           "instruction). Queued for labelling, they also enter the Failure labelling page as "
           "imported items, and `tap data export-rollouts` writes them back with their labels.")
queue = st.checkbox("Queue the imported episodes for failure labelling", value=True,
                    key="lerobot_queue")
typed = st.text_input("A dataset folder inside the workspace", key="lerobot_path",
                      placeholder="incoming/my_robot")
upload = st.file_uploader("Or upload a zip of one dataset", type=["zip"], key="lerobot_zip")
if upload is not None and st.button("Unpack the zip", key="lerobot_unpack"):
    with shows_errors():  # every member is checked first: nothing leaves incoming/<name>
        with st.spinner(f"Unpacking {upload.name} ..."):
            folder = unpack_dataset_zip(upload.getvalue(), root / "incoming",
                                        Path(upload.name).stem)
        st.success(f"Unpacked into `{folder.relative_to(root)}`: import it below.")
folders = inventory.lerobot_datasets(root)
if typed.strip():
    with shows_errors():
        folders = [resolve_in_workspace(typed.strip()), *folders]
for folder in dict.fromkeys(folders):
    rel = folder.relative_to(root)
    if st.button(f"Import `{rel}`", key=f"import:{rel}"):
        bar = st.progress(0.0, text=f"Importing {rel} ...")
        with shows_errors():
            written = intake.import_dataset(folder, root)
            bar.progress(0.5, text=f"{plural(len(written), 'episode')} read; queueing them ...")
            queued = intake.queue_dataset(written, folder.name, root).summary if queue else ""
            st.success(f"Imported {plural(len(written), 'episode')} into "
                       f"`datasets/{folder.name}`" + (f"; {queued}." if queue else "."))
        bar.empty()

st.subheader("Results stores")
stores = inventory.results_stores(root)
for store in stores:
    summary = inventory.results_summary(store)
    st.markdown(f"`{store.relative_to(root)}`: {plural(int(summary['episodes'].sum()), 'episode')}")
    if not summary.empty:
        st.dataframe(summary, hide_index=True, width="stretch")
if not stores:
    st.info("No results yet. Evaluate a checkpoint with `tap evaluate`.")
