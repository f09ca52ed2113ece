"""The Failure labelling page's tabs beside the labelling itself: the Summary (shares beside
the paper's, agreement, annotator quality, disagreements) and the Import / export tab (label
files out and in, a folder of failure videos in). Computed in tap_core.views.labelling."""

from __future__ import annotations

import pandas as pd
import streamlit as st

from tap_core import identity
from tap_core.failures import agreement, label_export, label_import
from tap_core.plotting import figure_bytes
from tap_core.store import LabelStore
from tap_core.views import labelling as views
from tap_core.workspace import workspace_dir
from workbench.ui import shows_errors


@st.cache_data(show_spinner=False, max_entries=16)
def cached_shares_png(share_table: pd.DataFrame) -> bytes:
    """The execution/semantic share chart as PNG (re-drawn only when the shares change)."""
    return figure_bytes(agreement.shares_figure(share_table), "png", dpi=110)


def summary_tab(store: LabelStore, actor: identity.Actor, blind: bool) -> None:
    """Shares beside the paper's, agreement, suggestion agreement, each annotator's accuracy on
    gold and kappa against the others (a reviewer sees everyone's, an annotator their own), and
    the disagreements (a reviewer's)."""
    numbers = views.summary(store, actor)
    if numbers is None:
        st.info("No labels yet: the summary appears after the first saved label.")
        return
    st.image(cached_shares_png(numbers.shares))
    st.dataframe(numbers.shares, hide_index=True, column_config={
        col: st.column_config.NumberColumn(label, format=fmt)
        for col, (label, fmt) in views.SHARE_COLUMNS.items()})
    for col, (label, value, why) in zip(st.columns(3), numbers.metrics(), strict=True):
        col.metric(label, value, help=why)
    dis = numbers.disagreements
    if len(numbers.quality):
        st.markdown("**Annotators: accuracy on gold episodes and kappa against the others** "
                    "(95% intervals: Wilson, and resampled episodes)")
        st.dataframe(numbers.quality, hide_index=True)
    if len(dis) and identity.may(actor, "review") and not blind:  # labels: not while blind
        st.dataframe(dis, hide_index=True)


def exchange_tab(store: LabelStore, actor: identity.Actor) -> None:
    """Export, import of another annotator's file, and import of a folder of videos (the
    admin role's); an export is built when it is clicked, so it holds what other tabs saved."""
    try:
        identity.require(actor, "import")
    except identity.PermissionRefused as err:
        st.info(f"{err}.", icon=":material/lock:")
        return
    a, b = st.columns(2)
    every = a.checkbox("CSV: every episode, not only the labelled ones", key="csv_all")
    a.download_button("Export CSV", lambda: label_export.export_csv(store, labelled_only=not every),
                      "failure_labels.csv", "text/csv")
    b.download_button("Export JSON", lambda: label_export.export_json(store),
                      "failure_labels.json", "application/json")
    up = st.file_uploader("Import another annotator's export (CSV or JSON)", type=["csv", "json"])
    if up is not None and st.button("Merge this file", key="merge"):
        merge_upload(store, up, actor)
    st.subheader("Import failure videos")
    folder = st.text_input("Folder of MP4 files (inside the workspace)", key="video_folder")
    meta = st.text_input("Metadata CSV (optional, column 'file')", key="video_meta")
    if st.button("Import videos", key="import_videos") and folder:
        import_video_folder(store, folder, meta)


def merge_upload(store: LabelStore, up, actor: identity.Actor) -> None:
    """Merge an uploaded label file in one transaction; a bad file merges nothing. Its labels
    keep the file's annotators, marked as imported by this admin."""
    with shows_errors() as shown:
        rep = label_import.import_labels(store, up.getvalue(), views.upload_format(up.name),
                                     name=up.name, imported_by=actor.name)
    if shown.failed:
        return
    st.success(views.merge_text(rep))


def import_video_folder(store: LabelStore, folder: str, meta: str) -> None:
    """Import a workspace folder of videos (with an optional metadata CSV)."""
    with shows_errors() as shown:
        rep = views.import_video_folder(store, folder, meta, workspace_dir())
    if shown.failed:
        return
    st.session_state.flash = views.import_text(rep)
    st.rerun()
