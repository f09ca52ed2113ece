"""Attention (Grad-CAM): where Stage 1, Stage 2 and Standard BC look, measured against the
scene's segmentation, with sanity checks and figure export."""

from __future__ import annotations

import numpy as np
import streamlit as st

from tap_core.attention import gradcam
from tap_core.attention.gradcam import AttentionConfig
from tap_core.checkpoint import CheckpointEntry
from tap_core.data.episode import Episode
from tap_core.model import TapPolicy
from tap_core.plotting import colour_bar, overlay
from tap_core.policies.spec import SPEC_HELP
from tap_core.sim import SCENARIOS, TASKS
from tap_core.views import attention as views
from tap_core.views.attention import COLUMNS, TARGET_CHOICES, reads_instruction
from tap_core.workspace import workspace_dir
from workbench.attention_panels import (
    aggregate_panel,
    export_panel,
    feature_column,
    feature_picker,
    probes_panel,
    sanity_panel,
    story_panel,
    swap_panel,
)
from workbench.attention_state import compute_map, episode_of, episode_scale, loaded, stamp, title
from workbench.ui import shows_errors

NONE = "(none)"


# ----------------------------------------------------------------------------- controls
def pick_checkpoints(root) -> dict[str, CheckpointEntry]:
    """Checkpoint selectors, defaulting to the fixtures' stage1 / stage2 / bc checkpoints."""
    found, defaults = views.checkpoint_entries(root)
    if not found:
        st.info("No checkpoints in the workspace yet. Train some with `tap train` / "
                "`tap experiment`, or copy .safetensors + .json files into its `checkpoints/`.")
        st.stop()
    own = st.text_input("Your own policy (optional)", key="own_policy_spec",
                        placeholder="callable:my_pkg.policies:load@/path/to/weights",
                        help=f"Add any policy to the pickers below: {SPEC_HELP}. A "
                        "policy whose attribution() names a layer gets Grad-CAM, region masses "
                        "and sanity checks like the native ones.").strip()
    if own:
        with shows_errors():
            found.append(views.own_entry(own, root))
    missing = views.missing_defaults(defaults)
    if missing:
        st.info(f"No fixtures' {' / '.join(missing)} checkpoint found in `checkpoints/` "
                "(a sidecar stage inverse_dynamics / behavior_cloning and 'stage1' / 'stage2' in "
                "the name); pick any checkpoint of the workspace below.")
    by_rel = {c.rel: c for c in found}
    chosen = {}
    for col, role in zip(st.columns(3), COLUMNS, strict=True):
        options = ([NONE] if role == "bc" else []) + list(by_rel)
        default = defaults[role].rel if defaults[role] else (NONE if role == "bc" else None)
        rel = col.selectbox(COLUMNS[role], options, key=f"ckpt_{role}",
                            index=options.index(default) if default in options else 0,
                            format_func=lambda r: r if r == NONE else f"{r} [{by_rel[r].stage}]")
        if rel != NONE:
            chosen[role] = by_rel[rel]
            col.text_input("Column title", key=f"title_{role}", max_chars=60,
                           placeholder=views.default_title(role, chosen[role]),
                           help="what the maps, tables and exported figures call this column")
    return chosen


def pick_source(root, size: int) -> tuple[tuple, Episode] | None:
    """Episode + frame from the workspace, or a live sim scene (task, scenario, seed)."""
    if st.radio("Frame from", ["Episode", "Live sim"], horizontal=True, key="source") == "Episode":
        eps = views.source_episodes(root)
        if not eps:
            st.info("No episodes in the workspace (folders holding `episodes/`). Collect some "
                    "with `tap collect`, or use the live sim.")
            return None
        path = st.selectbox("Episode", eps, key="episode",
                            format_func=lambda p: str(p.relative_to(root)))
        source = ("episode", str(path), stamp(path))
    else:
        a, b, c, d = st.columns(4)
        task = a.selectbox("Task", list(TASKS), key="live_task")
        scenario = b.selectbox("Scenario", list(SCENARIOS), key="live_scenario")
        seed = int(c.number_input("Seed", 0, 10_000, 0, key="live_seed"))
        steps = int(d.number_input("Expert steps", 0, 40, 0, key="live_steps",
                                   help="how many expert steps the scene has run"))
        source = ("live", task, scenario, seed, steps, size)
    return source, episode_of(source)


def definitions(table: dict[str, str]) -> str:
    return "\n\n".join(f"**{k}**: {v}" for k, v in table.items())


def pick_method(layers: list[str]) -> AttentionConfig:
    """Target, method, layer and SmoothGrad controls -> the attention config; the defaults
    (AttentionConfig's) are chosen on purpose and each control shows its definition."""
    default = AttentionConfig()
    a, b, c, d = st.columns(4)
    target = a.selectbox("Target", TARGET_CHOICES, key="target", help=definitions(
        gradcam.TARGET_DEFINITIONS), index=TARGET_CHOICES.index(default.target))
    method = b.selectbox("Method", gradcam.METHODS, key="method",
                         format_func=gradcam.METHOD_LABELS.get)
    if method in gradcam.PIXEL_METHODS:  # these attribute the input pixels: no layer to pick
        layer = default.layer
        c.caption("attributes the input pixels (no layer)")
        where = "**Input pixels**: the attribution is computed for each pixel of the frame."
    else:
        layer = c.selectbox("Layer of phi", layers, key="layer",
                            help=definitions(gradcam.LAYER_DEFINITIONS),
                            index=layers.index(default.layer) if default.layer in layers else 0)
        where = f"**Layer** {layer}: {gradcam.LAYER_DEFINITIONS.get(layer.split('.')[0], '')}."
    smooth = int(d.number_input("SmoothGrad samples", 0, 32, 0, key="smoothgrad",
                                help="0: off; otherwise the map is averaged over noisy copies"))
    st.caption(f"**Target** {target}: "
               f"{gradcam.TARGET_DEFINITIONS[gradcam.parse_target(target)[0]]}. {where}")
    return AttentionConfig(target=target, method=method, layer=layer, smoothgrad_samples=smooth)


# ----------------------------------------------------------------------------- the frame
def show_frame(chosen, source, ep: Episode, frame: int, text: str, cfg: AttentionConfig,
               norm: str, pick=None) -> None:
    """Frame | one overlay per checkpoint (| the picked dictionary feature), a colour bar and
    this frame's region masses."""
    maps, key = {}, tuple(vars(cfg).values())
    for role, entry in chosen.items():
        with shows_errors(f"{title(role, entry)}: "):
            maps[role] = compute_map(role, *views.entry_ref(entry), source, frame, text, key)
    image = np.asarray(ep.frames[frame])
    cols = st.columns(1 + len(chosen) + (pick is not None))
    if pick is not None:
        feature_column(cols[-1], pick, source, ep, frame, text, norm)
    cols[0].image(image, caption=f"frame {frame}", width="stretch")
    scales = [episode_scale(r, *views.entry_ref(chosen[r]), source, text, key)
              for r in maps] if norm == "shared" else None
    scaled = dict(zip(maps, gradcam.normalise_maps(list(maps.values()), norm, scales), strict=True))
    for col, role in zip(cols[1:1 + len(chosen)], chosen, strict=True):
        if role in scaled:
            col.image(overlay(image, scaled[role]), width="stretch",
                      caption=f"{title(role, chosen[role])} · max {maps[role].max():.3g}")
    if not maps:
        return
    st.image(colour_bar(1.0, "share of the model's 99th percentile over the episode"
                        if norm == "shared" else "share of each map's max"))
    st.caption(gradcam.describe_attention(cfg, norm))
    if ep.seg is None:
        st.caption("This frame has no segmentation, so no region masses.")
        return
    titled = {title(r, chosen[r]): m for r, m in maps.items()}
    st.markdown("**Region masses of this frame** (share of positive attention)")
    st.dataframe(views.mass_table(titled, np.asarray(ep.seg[frame])).style.format("{:.3f}"),
                 width="stretch")
    st.caption(views.peaks_text(titled, np.asarray(ep.seg[frame])))


# ----------------------------------------------------------------------------- page
@st.fragment
def interactive(root, chosen) -> None:
    """Everything a control changes: reruns alone, not the whole page."""
    with shows_errors():  # a fragment's own: its errors do not reach the page's block
        _interactive(root, chosen)


def _interactive(root, chosen) -> None:
    # the first native policy sets the frame size and the layer list (adapters name their own)
    policy = next((p for p in loaded(chosen)[0].values() if isinstance(p, TapPolicy)), None)
    picked = pick_source(root, policy.cfg.image_size if policy else 224)
    if picked is None:
        return
    source, ep = picked
    if ep.num_steps < 1:
        st.error("This episode has no step (a frame needs its next frame).")
        return
    place = abs(hash(source[:-1] if source[0] == "episode" else source))
    if st.session_state.get("frame_of") != place:  # another episode: open on its approach
        st.session_state["frame_of"] = place
        st.session_state["frame"] = views.opening_frame(ep)
    frame = (st.slider("Frame", 0, ep.num_steps - 1, key="frame",
                       help="opens on the frame where the gripper has closed half its distance "
                            "to the target") if ep.num_steps > 1 else 0)
    # task-agnostic episodes carry no instruction; offer the task's own phrasing
    text = st.text_input("Instruction (Stage 2 / BC)", ep.instruction or ep.meta.get(
        "task_instruction", ""), key=f"instr_{place}",
        placeholder="type an instruction, e.g. put the carrot on the plate",
        help="type another instruction to see how Stage 2 attention moves")
    if not text.strip() and any(reads_instruction(r) for r in chosen):
        why = "" if ep.instruction else " (a task-agnostic play episode has none)"
        st.info(f"No instruction{why}: type one above to see Stage 2 and BC. Stage 1 needs "
                "none.")
        chosen = {r: e for r, e in chosen.items() if not reads_instruction(r)}
        if not chosen:
            return
    cfg = pick_method(gradcam.spatial_layers(policy) if policy else [AttentionConfig.layer])
    norm = st.radio("Colour scale", gradcam.NORMALISATIONS, horizontal=True, key="norm",
                    index=gradcam.NORMALISATIONS.index("per_map"),
                    format_func={"per_map": "per map",
                                 "shared": "per model, over the episode (p99)"}.get,
                    help=definitions(gradcam.NORMALISATION_DEFINITIONS))
    pick = feature_picker()
    show_frame(chosen, source, ep, frame, text, cfg, norm, pick)
    for label, panel, args in (
            ("Aggregate over episodes (bootstrap 95% intervals)", aggregate_panel,
             (root, chosen, cfg)),
            ("Instruction swap: the same frame under another instruction", swap_panel,
             (chosen, source, ep, frame, text, cfg, norm)),
            ("Representation probes: what each model's features encode", probes_panel,
             (root, chosen)),
            ("Sanity checks (Adebayo et al., 2018)", sanity_panel, (chosen, ep, frame, text, cfg)),
            ("Export", export_panel, (chosen, source, ep, frame, text, cfg, norm, pick))):
        with st.expander(label):
            panel(*args)


st.title("Attention (Grad-CAM)")
st.caption("Stage 1 (inverse dynamics, no text) vs Stage 2 (behaviour cloning with the "
           "instruction): where does each look? The paper claims Stage 1 attends to the gripper "
           "and manipulable objects and Stage 2 concentrates on the gripper.")
workspace = workspace_dir()
with shows_errors():
    picked_ckpts = pick_checkpoints(workspace)
    if not picked_ckpts:
        st.info("Pick at least one checkpoint.")
        st.stop()
    story_panel(workspace, picked_ckpts)
    interactive(workspace, picked_ckpts)
