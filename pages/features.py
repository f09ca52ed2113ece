"""Features: the sparse dictionaries of what each policy's layers hold (tap features train),
a feature's top-activating frames with its map over the frame, its correlations with the
simulator's state and the actions, its generality, and a steered run beside the unsteered one
from one state."""

from __future__ import annotations

import streamlit as st

from tap_core.sim import TASKS
from tap_core.video import mp4_bytes
from tap_core.views import features as views
from workbench.ui import shows_errors

st.title("Features (sparse dictionaries)")
st.caption("TopK sparse autoencoders on phi's spatial and pooled maps, the keypoints and "
           "f_theta's readout, written by `tap features train` (docs/features.md).")


@st.cache_data(show_spinner="Rendering the top frames...", max_entries=64)
def top_frames(folder: str, model: str, layer: str, feature: int):
    return views.top_frames(folder, model, layer, feature, n=4)


@st.cache_data(show_spinner="Running the policy, unsteered and steered...", max_entries=16)
def side_by_side(folder: str, model: str, layer: str, feature: int, task: str, seed: int,
                 alpha: float, ablate: bool):
    return views.steered_side_by_side(folder, model, layer, feature, task, seed, alpha, ablate)


with shows_errors():
    folder = str(views.default_folder())
    options = views.choices(folder)
    left, right = st.columns(2)
    model = left.selectbox("Model", list(options))
    layer = right.selectbox("Layer", options[model])
    rec = views.reconstruction(folder, model, layer)
    cols = st.columns(5)
    cols[0].metric("Fraction of variance explained", f"{rec['fve']:.3f}")
    cols[1].metric("L0", f"{rec['l0']:.1f}")
    cols[2].metric("Dead features", f"{rec['dead']:.1%}")
    cols[3].metric("Action error, spliced", f"{rec['action_err']:.3f}")
    cols[4].metric("Action kept", f"{rec['recovered']:.1%}")
    table = views.feature_table(folder, model, layer)
    st.dataframe(table, hide_index=True, height=240)
    feature = st.selectbox("Feature", list(table["feature"]),
                           format_func=lambda f: views.feature_label(table, f))

    st.subheader("Top-activating frames")
    with shows_errors():
        shots = top_frames(folder, model, layer, int(feature))
        if not shots:
            st.info("This feature never fires on the dictionary's frames.")
        for col, shot in zip(st.columns(max(len(shots), 1)), shots, strict=False):
            col.image(shot.image, caption=shot.caption, width="stretch")

    corr_col, gen_col = st.columns([2, 1])
    corr = views.correlations(folder, model, layer, int(feature))
    corr_col.subheader("Correlations")
    corr_col.bar_chart(corr, x="quantity", y="r", horizontal=True)
    gen_col.subheader("Generality")
    gen_col.dataframe(views.generality(table, int(feature)), hide_index=True)

    st.subheader("Steered beside unsteered, from one state")
    a, b, c, d = st.columns(4)
    task = a.selectbox("Task", list(TASKS), key="steer_task")
    seed = int(b.number_input("Seed", 0, 2**31 - 1, 30000, key="steer_seed"))
    ablate = c.toggle("Ablate instead of adding", key="steer_ablate")
    alpha = d.slider("alpha (x typical activation)", -10.0, 10.0, 4.0, 0.5,
                     disabled=ablate, key="steer_alpha")
    if st.button("Run unsteered and steered", type="primary"):
        with shows_errors():
            run = side_by_side(folder, model, layer, int(feature), task, seed, alpha, ablate)
            st.caption(f"left: unsteered · right: {run.intervention}")
            st.video(mp4_bytes(run.frames))
            st.dataframe(run.measures, hide_index=True)
