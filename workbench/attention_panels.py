"""The Attention page's panels: a dictionary feature's map beside the frame's Grad-CAM, and
below the frame the claim over episodes, aggregates, the instruction swap, representation
probes, sanity checks and the export; widgets and calls."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import streamlit as st

from tap_core.attention import figures, gradcam, probes
from tap_core.attention.gradcam import AttentionConfig, normalise_maps
from tap_core.attention.regions import measure_episodes, pointing_summary, summarize_masses
from tap_core.checkpoint import ROLES
from tap_core.data.episode import Episode, list_episodes
from tap_core.features.layers import SPATIAL
from tap_core.model import TapPolicy
from tap_core.plotting import FORMATS, figure_bytes, overlay
from tap_core.sim import SCENARIOS, other_instructions
from tap_core.views import attention as views
from tap_core.views import features as fviews
from tap_core.views.attention import reads_instruction, signature
from tap_core.workspace import workspace_dir
from workbench.attention_state import (
    compute_map,
    episode_at,
    episode_of,
    load_episode,
    load_policy,
    loaded,
    stamp,
    title,
)
from workbench.ui import fresh, keep, shows_errors

CUSTOM = "(type one)"


@st.cache_data(show_spinner="Measuring where each model looks, over every frame of the "
               "workspace's instructed demos (once per checkpoint version)...", max_entries=8)
def story_masses(models: tuple, episodes: tuple):
    """Region masses with bootstrap 95% intervals of each (title, role, ckpt, mtime) model over
    every frame of the episodes (path, mtime), with the default attention settings."""
    return views.story_masses({t: load_policy(c, s) for t, _, c, s in models},
                              {t: ROLES[r].goal for t, r, _, _ in models},
                              ((Path(p).name, load_episode(p, s)) for p, s in episodes))


# ----------------------------------------------------------------------------- a feature
Pick = tuple[str, str, str, int]  # (dictionary folder, model, layer, feature)


def feature_picker() -> Pick | None:
    """A dictionary feature (`tap features train`'s, in the workspace's folder) to draw beside
    the frame's Grad-CAM, or None while the toggle is off."""
    if not st.toggle("A dictionary feature beside Grad-CAM", key="feat_on",
                     help="a sparse dictionary's feature on this frame: its map over the frame "
                          "for phi's spatial map, its activation for the other layers"):
        return None
    folder = str(fviews.default_folder())
    with shows_errors() as shown:
        options = fviews.choices(folder)
    if shown.failed:
        return None
    a, b, c = st.columns([1, 1, 3])
    model = a.selectbox("Dictionary of", list(options), key="feat_model")
    layer = b.selectbox("Layer", options[model], key=f"feat_layer:{model}",
                        help="phi_map is spatial: its features have a map over the frame")
    with shows_errors() as shown:
        table = fviews.feature_table(folder, model, layer)
    if shown.failed:
        return None
    feature = c.selectbox("Feature (the most state-correlated first)", list(table.feature),
                          key=f"feat_feature:{model}:{layer}",
                          format_func=lambda f: fviews.feature_label(table, f))
    return folder, model, layer, int(feature)


@st.cache_data(show_spinner="Reading the feature...", max_entries=256)
def feature_frame(pick: Pick, source: tuple, frame: int, text: str) -> fviews.FeatureOnFrame:
    """One feature on one frame of the episode a source key names (cached per input)."""
    return fviews.feature_on_frame(*pick, np.asarray(episode_of(source).frames), frame, text)


@st.cache_data(show_spinner="Scaling the feature over the episode...", max_entries=64)
def feature_scale(pick: Pick, source: tuple, text: str) -> float:
    """The feature's 'shared' colour scale: its map's 99th percentile over the episode."""
    return gradcam.percentile_scale(fviews.feature_maps(*pick, np.asarray(
        episode_of(source).frames), text))


def feature_column(col, pick: Pick, source: tuple, ep: Episode, frame: int, text: str,
                   norm: str) -> None:
    """The feature beside the Grad-CAM maps: its map over the frame, scaled like them (per map
    or by its 99th percentile over the episode), or its activation for a layer not spatial."""
    _, model, layer, feature = pick
    with shows_errors(f"{model} / {layer} #{feature}: ", show=col.error):
        got = feature_frame(pick, source, frame, text)
        if got.map is None:
            col.metric(f"{model} · {layer} #{feature}", f"{got.activation:.3g}",
                       help="the feature's activation on this frame")
            col.caption(f"{got.label}. {layer} is not spatial: no map, its activation on this "
                        f"frame instead (typical when active: {got.typical:.3g}).")
            return
        scales = [feature_scale(pick, source, text)] if norm == "shared" else None
        shown = normalise_maps([got.map], norm, scales)[0]
        st.session_state["feature_shown"] = (pick, source, frame, shown)
        col.image(overlay(np.asarray(ep.frames[frame]), shown), width="stretch",
                  caption=f"{model} · {layer} {got.label} · max {got.activation:.3g}")


def feature_export(pick: Pick | None, text: str) -> views.FeatureMaps | None:
    """The export grid's feature column (a spatial feature's raw map of each row's frame)."""
    if pick is None or pick[2] not in SPATIAL:
        return None
    return (f"{pick[1]} · {pick[2]} #{pick[3]}",
            lambda ep, t: fviews.feature_on_frame(*pick, np.asarray(ep.frames), t, text).map)


def story_panel(root, chosen) -> None:
    """The paper's claim, measured first: where Stage 1, Stage 2 and BC put their attention
    over all frames of the workspace's instructed demos, with intervals and chance."""
    eps = views.measurable_episodes(root, chosen, episode_at)[:8]
    if not eps:
        return
    models = tuple((title(r, e), r, *views.entry_ref(e)) for r, e in chosen.items())
    with shows_errors() as shown:
        summary = story_masses(models, tuple((str(p), stamp(p)) for p in eps))
    if shown.failed or summary.empty:
        return
    st.markdown(f"**Where each model looks**, over every frame of {len(eps)} instructed demo"
                f"{'s' if len(eps) > 1 else ''} of the workspace (default settings: "
                f"{gradcam.METHOD_LABELS[AttentionConfig().method]}, bootstrap 95% intervals; "
                "black ticks: each region's share of the pixels, the chance level)")
    st.image(figure_bytes(figures.region_mass_figure(summary), "png", dpi=130))
    st.caption(f"{views.claim_text(summary)}.{views.few_episodes_note(len(eps))} The view "
               "below is one frame, with every setting open.")


def aggregate_panel(root, chosen, cfg: AttentionConfig) -> None:
    """Region masses over many frames of many episodes with bootstrap 95% intervals."""
    eps = views.measurable_episodes(root, chosen, episode_at)
    if not eps:
        st.info("No episodes with segmentation (and an instruction, for Stage 2 / BC) in the "
                "workspace to aggregate over.")
        return
    a, b = st.columns(2)
    n_eps = int(a.number_input("Episodes", 1, len(eps), min(20, len(eps)), key="agg_episodes"))
    stride = int(b.number_input("Every n-th frame", 1, 50, 1, key="agg_stride"))
    if st.button("Compute aggregate", key="agg_run", icon=":material/calculate:"):
        models, kinds = loaded(chosen)
        progress = st.progress(0.0, text="attributing...")
        with shows_errors():
            records, segs = measure_episodes(
                models, ((p.name, episode_at(p)) for p in eps[:n_eps]), stride=stride,
                config=cfg, kinds=kinds,
                on_episode=lambda i: progress.progress(i / n_eps, text=f"{i}/{n_eps} episodes"))
            keep("agg_result", signature(chosen, cfg),
                 (summarize_masses(records, segs), pointing_summary(records)))
        progress.empty()
    summary, pointing = fresh("agg_result", signature(chosen, cfg)) or (None, None)
    if summary is not None and not summary.empty:
        st.image(figure_bytes(figures.region_mass_figure(summary), "png", dpi=150))
        st.dataframe(summary.style.format({c: "{:.3f}" for c in
                                           ("share", "lo", "hi", "chance", "peak_rate")}),
                     hide_index=True, width="stretch")
        st.markdown("**Pointing game** (is the map's peak on the gripper or the target?)")
        st.dataframe(pointing.style.format({c: "{:.3f}" for c in ("rate", "lo", "hi")}),
                     hide_index=True, width="stretch")


def swap_panel(chosen, source, ep: Episode, frame: int, text: str, cfg: AttentionConfig,
               norm: str) -> None:
    """Instruction swap: this frame under another task's instruction, map beside map, for the
    models that read one. A model whose map and action do not move ignores the instruction."""
    instructed = {r: e for r, e in chosen.items() if reads_instruction(r)}
    if not instructed:
        st.caption("None of the chosen models reads an instruction (Stage 1 reads o_t+1).")
        return
    if not st.toggle("Compare with another instruction", key="swap_on",
                     help="computes each instructed model's map again under the other text"):
        return
    other = st.selectbox("The other instruction", [*other_instructions(text), CUSTOM],
                         key="swap_text", help="another task's instruction on the same frame")
    if other == CUSTOM:
        other = st.text_input("Other instruction text", key="swap_custom").strip()
    if not other:
        return
    image = np.asarray(ep.frames[frame])
    seg = None if ep.seg is None else np.asarray(ep.seg[frame])
    head = st.columns([2, 3, 3])
    head[1].markdown(f"**{text}**")
    head[2].markdown(f"**{other}**")
    for role, entry in instructed.items():
        with shows_errors(f"{title(role, entry)}: "):
            pair = [compute_map(role, *views.entry_ref(entry), source, frame, t,
                                tuple(vars(cfg).values())) for t in (text, other)]
            row = st.columns([2, 3, 3])
            row[0].markdown(f"**{title(role, entry)}**  \nattention moved: "
                            f"{views.swap_shift(pair):.2f} (total variation; 0 same place, 1 "
                            "disjoint)")
            for col, t, m in zip(row[1:], (text, other), views.swap_maps(pair, norm),
                                 strict=True):
                col.image(overlay(image, m), width="stretch",
                          caption=f"{t}{views.masses_text(m, seg, t, ep.task)}")
    st.caption("Both maps of a model share one colour scale here (its 99th percentile over "
               "the pair) when the colour scale is per model; per map otherwise.")


def stage1_panel(chosen) -> None:
    """Each native Stage 1's own objective: its held-out inverse dynamics beside the linear
    oracle's, and its stopping rule, as its sidecar states them."""
    rows = []
    for role, entry in chosen.items():
        with shows_errors(f"{title(role, entry)}: "):
            row = views.stage1_row(title(role, entry), entry)
            rows += [row] if row else []
    if not rows:
        return
    st.markdown("**Inverse dynamics on held-out play** (Stage 1's own objective: R² of the "
                "translation, the linear oracle's ceiling in brackets)")
    table, unmeasured = views.stage1_table(rows)
    st.dataframe(table, hide_index=True, width="stretch")
    if unmeasured:
        st.caption("Measure it with `tap evaluate-stage1 CHECKPOINT --data HELD_OUT_PLAY "
                   "--write-sidecar` (held-out play: `tap collect play --seed 777 ...`).")


def probes_panel(root, chosen) -> None:
    """Representation probes (`tap probe`): what each native checkpoint's features encode, by
    ridge probes with whole episodes held out, and how alike two models' features are."""
    natives = {n: p for n, p in loaded(chosen)[0].items() if isinstance(p, TapPolicy)}
    stage1_panel(chosen)
    paths = probes.probe_episodes(root) if root.exists() else []
    need = probes.MIN_EPISODES
    if not natives or len(paths) < need:
        st.info(f"Probes need a native TAP checkpoint and {need} or more instructed episodes "
                f"with segmentation in the workspace; it has {len(paths)} (a probe holds whole "
                "episodes out, and with fewer its R² measures the episodes, not the features). "
                "Collect some with `tap collect`.")
        return
    n = int(st.number_input("Episodes", need, len(paths), min(20, len(paths)),
                            key="probe_episodes"))
    sig = signature(chosen, AttentionConfig(), "probes", n)
    if st.button("Compute probes", key="probe_run", icon=":material/query_stats:"):
        bar = st.progress(0.0, text="features ...")
        with shows_errors():
            keep("probe_result", sig, views.probe_results(
                natives, [(p.name, episode_at(p)) for p in paths[:n]],
                lambda done, text: bar.progress(done, text=text)))
        bar.empty()
    if (result := fresh("probe_result", sig)) is None:
        return
    table, cka = result
    st.image(figure_bytes(probes.probe_figure(table), "png", dpi=130))
    st.markdown("**Held-out R² of phi's pooled map** (mean over each target's dimensions; "
                "1 is a perfect linear read-out, 0 the mean)")
    st.dataframe(probes.phi_r2_table(table).style.format("{:.3f}"), width="stretch")
    st.markdown("**Linear CKA of phi's pooled map** (within task: each task's mean removed)")
    st.dataframe(cka.style.format({"within_task_cka": "{:.3f}", "global_cka": "{:.3f}"}),
                 hide_index=True, width="stretch")
    st.download_button("probes.csv", table.to_csv(index=False), file_name="probes.csv",
                       mime="text/csv", key="dl_probes", on_click="ignore")
    st.markdown("**Weight distance** ‖w − w_ref‖ / ‖w_ref‖ per module (0: unchanged), from "
                "each model's initialisation (re-drawn from the seed its sidecar names) and "
                "from every other model shown")
    st.dataframe(probes.weight_table(natives).style.format(
        {m: "{:.3f}" for m in probes.MODULES}), hide_index=True, width="stretch")


def sanity_panel(chosen, ep: Episode, frame: int, text: str, cfg: AttentionConfig) -> None:
    """Parameter randomisation and deletion curves for the current episode's frames."""
    n = int(st.number_input("Frames (from the current one)", 1, 32, 4, key="sanity_frames"))
    if not st.button("Run sanity checks", key="sanity_run", icon=":material/rule:"):
        return
    frames, curves = range(frame, min(frame + n, ep.num_steps)), {}
    for role, entry in chosen.items():
        with shows_errors(f"{title(role, entry)}: "):
            st.markdown(f"**{title(role, entry)}**: rank correlation with the maps of "
                        "re-initialised weights (near 0 means the maps depend on what was "
                        "learned)")
            table, curves[title(role, entry)] = views.sanity_checks(
                load_policy(*views.entry_ref(entry)), role, ep, frames, text, cfg)
            st.dataframe(table, hide_index=True)
    if curves:
        st.markdown("**Deletion curve**: action change when the top-k% attended pixels are "
                    "blanked, against as many random pixels (faithful maps lie above random)")
        st.image(figure_bytes(figures.deletion_figure(curves), "png", dpi=130))


def export_rows(ep: Episode, frame: int) -> list[int]:
    """The frames the export draws: the frame on screen, followed while "Follow the frame" is
    on (the rows are then shown, not edited: no widget state of an earlier frame can stand for
    this one); off, the rows the person picks, starting from the frame on screen."""
    options = list(range(ep.num_steps))
    if st.toggle("Rows follow the frame on screen", value=True, key="export_follow",
                 on_change=_start_picking, args=(frame,)):
        st.multiselect("Rows: frames of this episode", options, default=[frame], disabled=True,
                       key=f"export_frames_at:{frame}")
        return [frame]
    return st.multiselect("Rows: frames of this episode", options, key="export_frames")


def _start_picking(frame: int) -> None:
    if not st.session_state.get("export_follow"):
        st.session_state["export_frames"] = [frame]


def export_panel(chosen, source, ep: Episode, frame: int, text: str, cfg: AttentionConfig,
                 norm: str, pick: Pick | None = None) -> None:
    """Publication grid (PNG 300 dpi / PDF / SVG; with the picked spatial feature's map as its
    last column), attention MP4 and Rerun .rrd downloads."""
    frames = export_rows(ep, frame)
    extra = extra_rows(source)
    models, kinds = loaded(chosen)
    sig = signature(chosen, cfg, source, tuple(frames), tuple(extra), text, norm, pick)
    a, b, c = st.columns(3)
    if a.button("Export figure", key="export_figure", icon=":material/image:"):
        with shows_errors():
            keep("figure_files", sig, views.grid_files(
                models, kinds, views.episode_name(source), ep, frames or [frame],
                [(label, episode_of(other)) for label, other in extra], frame, config=cfg,
                instruction=text, normalisation=norm, feature=feature_export(pick, text)))
    if b.button("Render MP4", key="export_video", icon=":material/movie:"):
        with shows_errors():
            maps = figures.episode_maps(models, ep, instruction=text, config=cfg, kinds=kinds)
            keep("video_bytes", sig, figures.attention_video(ep.frames, maps, fps=ep.control_hz,
                                                     normalisation=norm))
    if c.button("Rerun recording", key="export_rrd", icon=":material/timeline:"):
        with shows_errors():
            maps = figures.episode_maps(models, ep, instruction=text, config=cfg, kinds=kinds)
            keep("rrd_bytes", sig, figures.rerun_recording(ep, maps))
    if files := fresh("figure_files", sig):
        st.image(files["png"], caption="attention grid (PNG, 300 dpi)")
        for col, (fmt, data) in zip(st.columns(len(files)), files.items(), strict=True):
            col.download_button(fmt.upper(), data, file_name=f"attention.{fmt}",
                                mime=FORMATS[fmt], key=f"dl_{fmt}", on_click="ignore")
    if video := fresh("video_bytes", sig):
        st.video(video)
        st.download_button("MP4", video, file_name="attention.mp4",
                           mime="video/mp4", key="dl_mp4", on_click="ignore")
    if rrd := fresh("rrd_bytes", sig):
        st.download_button("Rerun .rrd", rrd, file_name="attention.rrd",
                           mime="application/octet-stream", key="dl_rrd", on_click="ignore")
        st.caption("Open with `rerun attention.rrd` (pip install rerun-sdk==0.41).")


def extra_rows(source: tuple) -> list[tuple[str, tuple]]:
    """More grid rows from other domains: other scenarios of the live scene, or other
    episodes of the workspace; (row label, source key) pairs."""
    if source[0] == "live":
        picked = st.multiselect("More rows: the same scene under other scenarios",
                                [s for s in SCENARIOS if s != source[2]], key="export_scenarios")
        return [(s, ("live", source[1], s, *source[3:])) for s in picked]
    root = workspace_dir()
    others = [p for p in list_episodes(root) if str(p) != source[1]]
    picked = st.multiselect("More rows: other episodes (same frame index)", others,
                            key="export_episodes", format_func=lambda p: str(p.relative_to(root)))
    return [(p.name, ("episode", str(p), stamp(p))) for p in picked]
