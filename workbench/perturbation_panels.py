"""The Perturbation page's panels: what two runs did (replays, outcomes, actions, Grad-CAM over
time, downloads), a dictionary feature steered beside the unsteered run from the scene shown,
and the robustness sweep (background runs, progress, Wilson intervals, the stored azimuth
curve); widgets and calls."""

from __future__ import annotations

from functools import partial

import streamlit as st

from tap_core.attention.gradcam import AttentionConfig
from tap_core.evaluation import live, tables
from tap_core.evaluation.grids import sweep_dimensions
from tap_core.evaluation.protocol import EvalConfig
from tap_core.evaluation.runner import SweepTask, stored_rows
from tap_core.plotting import colour_bar, figure_bytes
from tap_core.store import LabelStore
from tap_core.video import mp4_bytes
from tap_core.views import features as fviews
from tap_core.views import perturbation as views
from tap_core.views.perturbation import GRID
from tap_core.workspace import default_db_url
from workbench.replay_panel import recording_download, replay_controls, replay_media
from workbench.ui import fresh, keep, shows_errors, workspace_relative


def show_runs(runs: list[live.PolicyRun]) -> None:
    """Replays and outcomes side by side, actions over time, Grad-CAM over time, downloads."""
    st.markdown("**Replays** (restored from the stored physics states)")
    size, overlays = replay_controls("pt_replay")
    store = LabelStore(default_db_url())
    try:
        episodes = [store.episode(r.episode_id) for r in runs]
        for col, run, episode in zip(st.columns(len(runs)), runs, episodes, strict=True):
            with col:
                st.markdown(f"**{run.name}**")
                replay_media(store, episode, key=f"pt_replay_{run.episode_id}", size=size,
                             overlays=overlays, onset_frame=None, stacked=True,
                             background=False)
            outcome(col, run)
        recording_download(store, [(r.name, e) for r, e in zip(runs, episodes, strict=True)],
                           key="pt_replay", size=size)
    finally:
        store.close()
    st.markdown("**Actions over time**")
    st.image(figure_bytes(live.actions_figure(runs), "png", dpi=110))
    gradcam_panel(runs)
    a, b = st.columns(2)
    a.download_button("Side-by-side MP4 (128 px policy input)",
                      data=partial(_side_by_side_mp4, runs),
                      file_name="perturbation-run.mp4", mime="video/mp4", on_click="ignore",
                      icon=":material/download:", key="pt_dl_mp4")
    b.download_button("Rerun recording with Grad-CAM (.rrd)",
                      data=partial(live.run_recording, runs),
                      file_name="perturbation-run.rrd", mime="application/octet-stream",
                      on_click="ignore", icon=":material/download:", key="pt_dl_rrd")
    st.caption("Open a recording with `rerun perturbation-run.rrd`.")


def outcome(col, run: live.PolicyRun) -> None:
    """A run's outcome and where it is stored."""
    line, stored = views.outcome_text(run)
    col.markdown(line)
    col.caption(stored)


def _side_by_side_mp4(runs: list[live.PolicyRun]) -> bytes:
    return mp4_bytes(live.side_by_side([r.rollout.frames for r in runs]))


def gradcam_panel(runs: list[live.PolicyRun]) -> None:
    """A frame slider over the rollout with each policy's Grad-CAM overlay (shared scale)."""
    with_maps = [r for r in runs if r.maps is not None and len(r.maps)]
    cfg = AttentionConfig()  # what rollout_maps computes
    st.markdown(f"**Grad-CAM over time** (phi.{cfg.layer}, target {cfg.target})")
    if not with_maps:
        st.caption("No Grad-CAM: the scripted expert has no policy network to attribute.")
        return
    n = max(len(r.maps) for r in with_maps)
    frame = st.slider("Frame", 0, max(0, n - 1), 0, key="pt_cam_frame") if n > 1 else 0
    for col, (image, caption) in zip(st.columns(len(runs)), views.gradcam_frames(
            with_maps, frame), strict=False):
        col.image(image, width=256, caption=caption)
    st.image(colour_bar(1.0, "share of each policy's 99th percentile over its rollout"))
    st.caption("Each policy is scaled by its own 99th percentile over the rollout, so a policy "
               "with smaller gradients is not blanked by the other; compare shapes, not "
               "colours, across policies.")


def steer_panel(task: str, seed: int, models: dict[str, str]) -> None:
    """One of the page's policies (a native checkpoint or a qwen_fast: folder) with a dictionary
    feature steered (alpha x its typical activation) or ablated, beside the same policy
    unsteered, both from the perturbed scene and seed shown above; what the steering changed,
    measured. A served policy's dictionaries are named, with why they are not steered here."""
    if not models:
        return
    folder = str(fviews.default_folder())
    name = st.selectbox("Policy to steer", list(models), key="pt_steer_policy",
                        help="one of the two policies picked above")
    with shows_errors() as shown:
        model, why = fviews.steering_target(models[name], folder)
        options = fviews.choices(folder).get(model, []) if model else []
        refused = fviews.steering_refusal(models[name]) if model else None
    if shown.failed:
        return
    if model is None or not options:
        st.info(f"No steering for {name}: {why}.")
        return
    st.caption(f"{name}: {why} · `{workspace_relative(folder)}`")
    if refused is not None:
        st.info(f"No steering for {name}: {refused}.")
        return
    a, b, c, d = st.columns([2, 4, 1.5, 2])
    layer = a.selectbox("Layer", options, key=f"pt_steer_layer:{model}")
    with shows_errors() as shown:
        table = fviews.feature_table(folder, model, layer)
    if shown.failed:
        return
    feature = b.selectbox("Feature (the most state-correlated first)", list(table.feature),
                          key=f"pt_steer_feature:{model}:{layer}",
                          format_func=lambda f: fviews.feature_label(table, f))
    ablate = c.toggle("Ablate", key="pt_steer_ablate", help="zero the feature instead of "
                      "adding its direction (the dictionary's error is kept)")
    alpha = float(d.number_input("alpha (x its typical activation)", -20.0, 20.0, 1.0, 0.5,
                                 key="pt_steer_alpha", disabled=ablate))
    pert = st.session_state.get("pt_perturbation")
    sig = (task, seed, pert, model, layer, int(feature), ablate, alpha)
    if st.button("Run unsteered and steered", icon=":material/tune:", key="pt_steer_run"):
        if pert is None:
            st.error("fix the perturbation above before running")
        else:
            bar = st.progress(0.0, text="unsteered: starting")
            with shows_errors():
                keep("pt_steered", sig, fviews.steered_side_by_side(
                    folder, model, layer, int(feature), task, seed, alpha, ablate, pert,
                    on_step=lambda done, text: bar.progress(min(done, 1.0), text=text),
                    policy=models[name]))
            bar.empty()
    stored = st.session_state.get("pt_steered")
    if stored:
        if fresh("pt_steered", sig) is None:
            st.caption("This run is from earlier settings; press Run to steer the current ones.")
        show_steered(stored[1])


def show_steered(run: fviews.SideBySide) -> None:
    """The two runs' replays side by side, their outcomes and what the steering changed."""
    st.video(mp4_bytes(run.frames))
    cols = st.columns(2)
    for col, row in zip(cols, run.measures.itertuples(), strict=True):
        col.markdown(f"**{row.run}** · entire: {'yes' if row.success else 'no'} · "
                     f"{row.steps} steps")
    st.caption(f"Left: unsteered · right: {run.intervention}; both from seed {run.seed}'s "
               "initial state of the scene above (128 px policy input).")
    st.markdown("**What the steering changed** (episode means; Δ = steered − unsteered)")
    st.dataframe(run.delta, hide_index=True, width="stretch")
    with st.expander("Every measure of both runs"):
        st.dataframe(run.measures, hide_index=True, width="stretch")


def sweep_panel(task: str, choices: dict[str, str]) -> None:
    """N trials per point for the chosen models: a grid over one dimension or the protocol."""
    mode = st.radio("Sweep over", [GRID, "Five-scenario protocol"],
                    horizontal=True, key="pt_sweep_mode")
    a, b, c, d = st.columns([3, 3, 1, 1])
    spec = a.text_input("Grid", "camera.azimuth=-30:30:10", key="pt_sweep_spec",
                        disabled=mode != GRID,
                        help="DIM=START:STOP:STEP or DIM=V1,V2; DIM: "
                             + ", ".join(sweep_dimensions()))
    picked = [st.session_state.get("pt_policy_a"), st.session_state.get("pt_policy_b")]
    labels = b.multiselect("Models", list(choices), key="pt_sweep_models",
                           default=views.sweep_models(picked, choices))
    trials = int(c.number_input("Trials/point", 1, 100, 4, key="pt_sweep_trials"))
    workers = int(d.number_input("Workers", 1, 8, 2, key="pt_sweep_workers"))
    st.caption("The grid runs on the scene shown above: the dimension it sweeps is the grid's, "
               "every other control's as shown (its episodes store that scene)."
               if mode == GRID else
               "The five-scenario protocol runs the paper's scenarios: the scene controls above "
               "do not apply to it.")
    with shows_errors() as shown:
        names = live.model_names(labels)
        cfg = views.sweep_config(mode, spec, task, {n: choices[lb] for n, lb in zip(
            names, labels, strict=True)}, trials, workers,
            st.session_state.get("pt_perturbation"), default_db_url())
    if shown.failed:
        return
    task_ = st.session_state.get("pt_sweep")
    running = task_ is not None and task_.running
    go, stop = st.columns([1, 5])
    if go.button("Run sweep", icon=":material/play_circle:", key="pt_sweep_run",
                 disabled=running):
        st.session_state["pt_sweep"] = SweepTask(cfg).start()
        running = True
    if stop.button("Cancel", icon=":material/stop_circle:", key="pt_sweep_cancel",
                   disabled=not running):
        st.session_state["pt_sweep"].cancel()
    st.fragment(run_every=1.0 if running else None)(sweep_progress)()
    show_sweep_results(cfg, mode, running)


def sweep_progress() -> None:
    """The running sweep's progress bar (polled each second); a full rerun when it ends."""
    task_ = st.session_state.get("pt_sweep")
    if task_ is None:
        return
    frac, text = views.sweep_progress(task_)
    if task_.running:
        st.progress(frac, text=text)
        st.session_state["pt_sweep_was_running"] = True
        return
    if task_.error:
        st.error(task_.error)
    else:
        st.progress(frac, text=text)
    if st.session_state.pop("pt_sweep_was_running", False):
        st.rerun(scope="app")


def show_sweep_results(cfg: EvalConfig, mode: str, running: bool = False) -> None:
    """Stored rows of this sweep: robustness curve with Wilson bands, and the tables. While the
    sweep runs, its progress bar alone counts the trials (this part is redrawn when it ends)."""
    with shows_errors() as shown:
        rows = stored_rows(cfg)
    if shown.failed:
        return
    if not len(rows):
        st.caption("No trials of this sweep are stored yet.")
        return
    if running:
        st.caption("The results so far; they are redrawn when the sweep ends.")
    else:
        st.caption(f"{len(rows)} of {cfg.n_trials} trials of this sweep are in the results "
                   "store.")
    if mode == GRID:
        curve = tables.robustness_curve(rows)
        if not curve.empty:
            st.image(figure_bytes(tables.curve_figure(curve), "png", dpi=130))
            st.dataframe(curve.round(1), hide_index=True, width="stretch")
    table = tables.scenario_table(rows)
    st.markdown("**Success (entire) per scenario, % [Wilson 95%] (n)**")
    st.dataframe(table, hide_index=True, width="stretch")
    with st.expander("Partial success (grasp) per scenario, %"):
        st.dataframe(tables.partial_table(rows), hide_index=True)


def stored_curve(root) -> None:
    """The experiment's camera-azimuth curve of the bundled policies, when the workspace has
    it."""
    path = views.azimuth_curve(root)
    if path is None:
        return
    with st.expander("The experiment's camera-azimuth curve (test seeds, selected checkpoints)"):
        with shows_errors() as shown:
            curve = tables.read_curve(path)
        if shown.failed:
            return
        st.caption(views.curve_text(curve))
        st.image(figure_bytes(tables.curve_figure(curve), "png", dpi=130))
        st.dataframe(curve.round(1), hide_index=True, width="stretch")
