"""What the Perturbation page shows, computed: its controls' values from a `Perturbation` and
back (colours, light axes, the custom instruction), which preset the controls still show, a
policy typed by spec, the sweep the controls describe, a run's outcome and a sweep's progress
in words, and the experiment's stored camera-azimuth curve."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from tap_core.attention.gradcam import normalise_maps
from tap_core.errors import TapError
from tap_core.evaluation.grids import on_scene, parse_sweep, perturbation_fields
from tap_core.evaluation.live import PolicyRun
from tap_core.evaluation.protocol import PAPER_SCENARIOS, EvalConfig, parse_models
from tap_core.evaluation.runner import SweepTask
from tap_core.experiment import EXPORTED_COMPARISONS
from tap_core.plotting import overlay
from tap_core.policies.spec import PolicyRef
from tap_core.sim import SCENARIOS, Perturbation
from tap_core.sim.perturb import DIMENSION, DIMENSIONS

WOOD = "wood (training)"  # the background-texture choice of no tablecloth
CUSTOM_TEXT = "custom text..."
GRID = "Grid over one dimension"  # the sweep mode over one dimension (else the protocol)
# control key -> (label, min, max, step, Perturbation field), from the one table of ranges
SLIDERS = {f"pt_{d.field}": (f"{d.label} ({d.unit})", float(d.low), float(d.high),
                             float(d.step), d.field) for d in DIMENSIONS if d.kind is float}
COUNT = DIMENSION["distractor_count"]
LIGHT_AXES = ("x", "y", "z")
AZIMUTH_CURVE = EXPORTED_COMPARISONS["azimuth_curve.csv"]  # where `tap experiment` puts it


def hex_colour(rgb: tuple[float, ...]) -> str:
    """An RGB colour in [0, 1] as the colour picker's '#rrggbb'."""
    return "#{:02x}{:02x}{:02x}".format(*(round(255 * c) for c in rgb))


def rgb_colour(text: str) -> tuple[float, float, float]:
    """The colour picker's '#rrggbb' as RGB in [0, 1]."""
    colour = text.lstrip("#")
    return tuple(int(colour[i:i + 2], 16) / 255 for i in (0, 2, 4))


def control_values(p: Perturbation) -> dict:
    """The value of every control (by its key) that shows a Perturbation."""
    values = {key: float(getattr(p, fld)) for key, (*_, fld) in SLIDERS.items()}
    values.update(pt_tablecloth=p.tablecloth or WOOD, pt_distractors=list(p.distractors),
                  pt_distractor_count=int(p.distractor_count))
    values.update({f"pt_light_{axis}": float(v)
                   for axis, v in zip(LIGHT_AXES, p.light_direction, strict=True)})
    values["pt_light_color"] = hex_colour(p.light_color)
    values["pt_instruction"] = p.instruction if isinstance(p.instruction, int) else 0
    values["pt_instruction_text"] = p.instruction if isinstance(p.instruction, str) else ""
    return values


def preset_variant(state: Mapping) -> tuple[str, int]:
    """(preset, variant) the controls name, the variant clipped to the preset's."""
    name = state["pt_preset"]
    return name, min(int(state.get("pt_variant", 0)), len(SCENARIOS[name]) - 1)


def edited_from_preset(state: Mapping) -> str | None:
    """The preset (and variant) the controls were loaded from, when they no longer show it."""
    if state.get("pt_preset") not in SCENARIOS:
        return None
    name, variant = preset_variant(state)
    shown = control_values(SCENARIOS[name].variant(variant))
    if all(state.get(k) == v for k, v in shown.items()):
        return None
    return name if len(SCENARIOS[name]) == 1 else f"{name} (variant {variant})"


def perturbation_of(state: Mapping, choice, text: str | None) -> Perturbation:
    """The Perturbation the control values describe (`choice`: a phrasing's index or
    CUSTOM_TEXT with `text`); raises TapError for values it refuses."""
    if choice == CUSTOM_TEXT and not text:
        raise TapError("the custom instruction is empty: type the instruction text")
    return Perturbation(
        **{fld: float(state[key]) for key, (*_, fld) in SLIDERS.items()},
        tablecloth=None if state["pt_tablecloth"] == WOOD else state["pt_tablecloth"],
        distractors=tuple(state["pt_distractors"]),
        distractor_count=0 if state["pt_distractors"] else int(state["pt_distractor_count"]),
        light_direction=tuple(float(state[f"pt_light_{a}"]) for a in LIGHT_AXES),
        light_color=rgb_colour(state["pt_light_color"]),
        instruction=text if choice == CUSTOM_TEXT else int(choice),
    )


def own_policy(spec: str, root: Path) -> tuple[str, str] | None:
    """(model name, path) of a policy typed by spec, checked as untrusted input (no code
    without the opt-in, no path outside the workspace); None when nothing is typed."""
    if not spec:
        return None
    (name, path), = parse_models([spec]).items()
    return name, str(PolicyRef.untrusted(path, [root]))


def scene_text(info: Mapping) -> str:
    """What the scene shown holds (LiveScene.describe), as the caption under its view."""
    dist = ", ".join(info["objects"]["distractor"]) or "none"
    return (f"**Instruction:** {info['instruction']}  \n**Target:** "
            f"{', '.join(info['objects']['target'])} · **distractors:** {dist}  \n"
            f"**Table:** {info['tablecloth']} · **camera at** {info['camera_pos']} m")


def gradcam_frames(runs: Sequence[PolicyRun], frame: int) -> list[tuple[np.ndarray, str]]:
    """(overlay, caption) of each run's Grad-CAM at `frame` (its last where it is shorter),
    each policy scaled by its own 99th percentile over its rollout."""
    out = []
    for run, maps in zip(runs, normalise_maps([r.maps for r in runs], "shared"), strict=True):
        t = min(frame, len(maps) - 1)
        out.append((overlay(run.rollout.frames[t], maps[t]),
                    f"{run.name} · t={t} · max {run.maps[t].max():.3g}"))
    return out


def sweep_models(picked: Sequence[str | None], choices: Mapping[str, str]) -> list[str]:
    """The models a sweep offers first: the two policies picked above (each once), else the
    last of the choices."""
    return list(dict.fromkeys(p for p in picked if p in choices)) or list(choices)[-1:]


def sweep_config(mode: str, spec: str, task: str, models: dict[str, str], trials: int,
                 workers: int, scene: Perturbation | None, store_url: str) -> EvalConfig:
    """The evaluation config of the sweep the controls describe: a grid runs on the scene shown
    (the swept dimension the grid's, every other control's as shown); the protocol runs the
    paper's five scenarios."""
    if mode == GRID:
        overrides = parse_sweep(spec)
        if scene is not None:
            overrides = on_scene(overrides, perturbation_fields(scene))
        return EvalConfig(models=models, tasks=[task], scenarios=list(overrides),
                          overrides=overrides, trials=trials, workers=workers,
                          store_url=store_url)
    return EvalConfig(models=models, tasks=[task], scenarios=list(PAPER_SCENARIOS),
                      trials=trials, workers=workers, store_url=store_url)


def outcome_text(run: PolicyRun) -> tuple[str, str]:
    """(outcome line, where it is stored) of one run."""
    ro = run.rollout
    line = (f"partial: {'yes' if ro.partial else 'no'} · entire: "
            f"{'yes' if ro.success else 'no'} · {len(ro.actions)} steps")
    if ro.success:
        return line, f"Stored as episode #{run.episode_id}."
    sugg = run.row.get("suggestion") or {}
    return line, (f"Stored as episode #{run.episode_id}: in the failure-labelling queue "
                  f"(suggested: {sugg.get('category', '?')} / {sugg.get('subtype', '?')}).")


def sweep_progress(task: SweepTask) -> tuple[float, str]:
    """(fraction done, what the progress bar says) of a sweep, running or ended."""
    frac = task.done / task.total if task.total else 1.0
    if task.running:
        what = "cancelling after the trials in flight" if task.cancelled else "running"
        return frac, f"{task.done}/{task.total} trials · {what}"
    word = "cancelled" if task.cancelled else "finished"
    return frac, (f"{task.done}/{task.total} trials · {word}"
                  + (" (Run sweep resumes; finished trials are not run again)"
                     if task.cancelled else ""))


def azimuth_curve(root: Path) -> Path | None:
    """The experiment's camera-azimuth curve in the workspace, where `tap experiment --compare
    azimuth` writes it (the fixtures carry one); None when there is none."""
    path = Path(root) / AZIMUTH_CURVE
    return path if path.is_file() else None


def curve_text(curve: pd.DataFrame) -> str:
    """What the stored azimuth curve holds, in words."""
    return (f"`{AZIMUTH_CURVE}`: {int(curve['trials'].sum())} trials, "
            f"{int(curve['trials'].max())} per point; held-out poses beyond the train pool's "
            "±2.5°. Bands: Wilson 95%.")
