"""Perturbation testing: move any perturbation by hand, watch two policies act from the same
perturbed initial state, steer a policy's dictionary feature beside its unsteered run, and turn
a dimension into a robustness curve."""

from __future__ import annotations

import time

import streamlit as st

from tap_core import sim
from tap_core.evaluation import live
from tap_core.policies.spec import SPEC_HELP
from tap_core.sim.objects import DISTRACTOR_OBJECTS
from tap_core.sim.perturb import MAX_DISTRACTORS, TABLECLOTHS
from tap_core.views import perturbation as views
from tap_core.views.perturbation import COUNT, CUSTOM_TEXT, LIGHT_AXES, SLIDERS, WOOD
from tap_core.workspace import workspace_dir
from workbench.perturbation_panels import show_runs, steer_panel, stored_curve, sweep_panel
from workbench.ui import fresh, keep, shows_errors

PREVIEW = 384


@st.cache_resource(show_spinner="Compiling the scene...", max_entries=8)
def live_scene(task: str, tablecloth: str | None, distractors: tuple[str, ...]) -> live.LiveScene:
    """One compiled env per (task, tablecloth, distractor set); the rest is applied in place."""
    return live.LiveScene(task, sim.Perturbation(tablecloth=tablecloth, distractors=distractors), 0)


# ----------------------------------------------------------------------------- controls
def load_preset() -> None:
    """Write the chosen preset variant's values into the controls (on_change callback)."""
    name, variant = views.preset_variant(st.session_state)
    st.session_state["pt_variant"] = variant
    set_controls(sim.SCENARIOS[name].variant(variant))


def set_controls(p: sim.Perturbation) -> None:
    """Session-state values of every control from a Perturbation."""
    st.session_state.update(views.control_values(p))


def controls(task: str) -> sim.Perturbation | None:
    """Every perturbation dimension as a control; the Perturbation they describe (or None
    after showing the error)."""
    ss = st.session_state
    if "pt_camera_azimuth" not in ss:
        set_controls(sim.Perturbation())
    cam, scene, light = st.columns(3)
    with cam:
        st.markdown("**Camera**")
        for key in list(SLIDERS)[:4]:
            label, low, high, step, _ = SLIDERS[key]
            st.slider(label, low, high, step=step, key=key)
    with scene:
        st.markdown("**Scene**")
        st.selectbox("Background texture", [WOOD, *TABLECLOTHS], key="pt_tablecloth")
        st.multiselect("Distractors (by name)", sorted(DISTRACTOR_OBJECTS), key="pt_distractors",
                       max_selections=MAX_DISTRACTORS,
                       help=f"at most {MAX_DISTRACTORS}; by name or by count, not both")
        st.slider("... or this many, drawn per seed", int(COUNT.low), int(COUNT.high),
                  key="pt_distractor_count", disabled=bool(ss["pt_distractors"]))
        label, low, high, step, _ = SLIDERS["pt_home_offset"]
        st.slider(label, low, high, step=step, key="pt_home_offset")
    with light:
        st.markdown("**Lighting and sensor**")
        for key in ("pt_light_intensity", "pt_noise_std", "pt_blur_sigma"):
            label, low, high, step, _ = SLIDERS[key]
            st.slider(label, low, high, step=step, key=key)
        st.color_picker("Light colour", key="pt_light_color")
        cols = st.columns(3)
        for col, axis in zip(cols, LIGHT_AXES, strict=True):
            col.number_input(f"light dir {axis}", -1.0, 1.0, step=0.1, key=f"pt_light_{axis}")
    phrasings = sim.task_class(task).instructions
    if ss.get("pt_instruction") not in (*range(len(phrasings)), CUSTOM_TEXT):
        ss["pt_instruction"] = 0
    choice = st.selectbox("Instruction", [*range(len(phrasings)), CUSTOM_TEXT],
                          key="pt_instruction",
                          format_func=lambda i: i if i == CUSTOM_TEXT else phrasings[i])
    text = None
    if choice == CUSTOM_TEXT:
        text = st.text_input("Instruction text", key="pt_instruction_text").strip()
    return build_perturbation(choice, text)


def build_perturbation(choice, text: str | None) -> sim.Perturbation | None:
    """The Perturbation of the current control values; shows the error for bad ones."""
    with shows_errors():
        return views.perturbation_of(st.session_state, choice, text)
    return None


@st.fragment
def scene_editor(task: str, seed: int) -> None:
    """Controls and the camera view; a control change reruns only this fragment."""
    pert = controls(task)
    st.session_state["pt_perturbation"] = pert
    if pert is None:
        return
    with shows_errors() as shown:
        t0 = time.perf_counter()
        scene = live_scene(task, pert.tablecloth, pert.distractor_names(seed))
        obs = scene.show(pert, seed)
        preview = scene.preview(PREVIEW, PREVIEW)
        ms = 1e3 * (time.perf_counter() - t0)
    if shown.failed:
        st.session_state["pt_perturbation"] = None
        return
    info = scene.describe()
    left, right = st.columns([1, 2])
    left.image(obs.rgb, caption="policy input (128x128, with sensor noise)", width=256)
    right.image(preview, caption=f"preview {PREVIEW}x{PREVIEW} (no sensor noise) · {ms:.0f} ms")
    left.caption(views.scene_text(info))
    edited = views.edited_from_preset(st.session_state)
    if edited:
        st.caption(f"Edited: the controls no longer show the preset {edited}; what is shown "
                   "is what runs.")


# ----------------------------------------------------------------------------- run
OWN_POLICY = "your own policy (a KIND:PATH spec)..."


def pick_policies(choices: dict[str, str], picks: list[str]) -> dict[str, str]:
    """Two policy selectors -> {model name: checkpoint or spec}. Besides the workspace's
    checkpoints, each side can name any policy by spec: a user's module
    (`callable:my_pkg.policies:load@/weights`), a Qwen2.5-VL folder, a native file."""
    labels, paths = [*choices, OWN_POLICY], []
    for col, side, pick in zip(st.columns(2), "AB", picks, strict=True):
        label = col.selectbox(f"Policy {side}", labels, index=labels.index(pick),
                              key=f"pt_policy_{side.lower()}")
        if label != OWN_POLICY:
            paths.append((label, choices[label]))
            continue
        spec = col.text_input(f"Policy {side} spec", key=f"pt_spec_{side.lower()}",
                              placeholder="callable:my_pkg.policies:load@/path/to/weights",
                              help=SPEC_HELP).strip()
        with shows_errors(show=col.error):
            named = views.own_policy(spec, workspace_dir())
            if named is not None:
                paths.append(named)
    names = live.model_names([label for label, _ in paths])
    return {n: path for n, (_, path) in zip(names, paths, strict=True)}


def run_panel(task: str, seed: int, models: dict[str, str]) -> None:
    """Run both policies from the same perturbed initial state and show what they did; or,
    with the instruction swap, Policy A twice: under the scene's instruction and another."""
    pert = st.session_state.get("pt_perturbation")
    other = swap_control(task, models)
    sig = (task, seed, pert, tuple(models.items()), other)
    if st.button("Run", type="primary", icon=":material/play_arrow:", key="pt_run"):
        if pert is None:
            st.error("fix the perturbation above before running")
        else:
            with shows_errors(), st.spinner("Rolling out..."):
                if other is None:
                    runs = live.run_policies(task, seed, pert, models)
                else:
                    (name, path), *_ = models.items()
                    runs = live.run_instruction_swap(task, seed, pert, name, path, other)
                keep("pt_runs", sig, runs)
    stored = st.session_state.get("pt_runs")
    if not stored:
        return
    if fresh("pt_runs", sig) is None:
        st.caption("These runs are from earlier settings; press Run to roll out the current ones.")
    show_runs(stored[1])


def swap_control(task: str, models: dict[str, str]) -> str | None:
    """The instruction swap's second instruction while it is on; None: the two policies."""
    if not st.toggle("Instruction swap: Policy A under a second instruction, in place of "
                     "Policy B", key="pt_swap", disabled=not models):
        return None
    others = sim.other_instructions(sim.task_class(task).instructions[0])
    other = st.selectbox("Second instruction", [*others, CUSTOM_TEXT], key="pt_swap_text",
                         help="another task's instruction, on the same scene and state")
    if other == CUSTOM_TEXT:
        other = st.text_input("Second instruction text", key="pt_swap_custom").strip()
    return other  # "" is refused by the run, with its reason


# ----------------------------------------------------------------------------- page
st.title("Perturbation testing")
st.caption("Move any perturbation by hand, roll out two policies from the identical perturbed "
           "initial state, and sweep a dimension into a robustness curve.")
root = workspace_dir()
top = st.columns([2, 1, 2, 1])
TASK_NAMES = [*sim.TASKS, *sim.SHARED_SCENE]  # the shared-table tasks: the grounding scenario
task = top[0].selectbox("Task", TASK_NAMES, index=TASK_NAMES.index("put_carrot_on_plate"),
                        key="pt_task", help="shared_<task>: every object of "
                        f"{' and '.join(sim.SHARED_SCENE_TASKS)} on one table, so only the "
                        "instruction names the target (the grounding scenario)")
seed = int(top[1].number_input("Seed", 0, 100_000, 1000, key="pt_seed"))
preset = top[2].selectbox("Preset", list(sim.SCENARIOS), key="pt_preset", on_change=load_preset,
                          format_func=lambda n: f"{n}: {sim.SCENARIOS[n].description}")
st.session_state.setdefault("pt_variant", 0)
top[3].number_input("Variant", 0, max(0, len(sim.SCENARIOS[preset]) - 1), key="pt_variant",
                    on_change=load_preset, disabled=len(sim.SCENARIOS[preset]) == 1)

scene_editor(task, seed)

st.header("Run two policies")
choices, picks, note = live.policy_choices(root)
if note:
    st.info(note)
models = pick_policies(choices, picks)
run_panel(task, seed, models)

st.header("Steer a feature: steered beside unsteered, from this state")
steer_panel(task, seed, models)  # a dictionary feature of Policy A or B (docs/features.md)

st.header("Robustness sweep")
stored_curve(root)
own = {name: path for name, path in models.items() if path not in choices.values()}
sweep_panel(task, {**choices, **own})  # policies named by spec above can be swept too
