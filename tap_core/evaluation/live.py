"""Interactive perturbation testing: live scenes and side-by-side policy runs.

- `LiveScene`: one compiled env per (task, tablecloth, distractor set); camera, lighting,
  home offset, noise and instruction are re-applied in place, so a control change costs a
  reset and a render.
- `run_policies`: two (or more) policies from the identical perturbed initial state, each
  rollout stored like an evaluation episode (video + trace, so a failure enters the labelling
  queue), with Grad-CAM over time, a side-by-side MP4 and a Rerun recording.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from tap_core.attention.gradcam import AttentionConfig, gradcam, normalise_maps
from tap_core.checkpoint import default_checkpoints, find_checkpoints
from tap_core.constants import CONTROL_HZ, IMAGE_SIZE
from tap_core.errors import ConfigError
from tap_core.evaluation.grids import perturbation_fields
from tap_core.evaluation.protocol import (
    EXPERT,
    Job,
    content_uid,
    fingerprint,
    model_name,
)
from tap_core.evaluation.rollout import PolicyAgent, cached_agent, record, rollout, rollout_env
from tap_core.evaluation.runner import eval_folder, release_gl
from tap_core.model import ACTION_NAMES, Stage
from tap_core.parallel import torch_threads
from tap_core.plotting import overlay
from tap_core.policies import AttributionUnavailable, discover
from tap_core.sim import Perturbation, make_env
from tap_core.store import LabelStore
from tap_core.workspace import default_db_url


# ----------------------------------------------------------------------------- live scenes
def structure_key(task: str, perturbation: Any, seed: int) -> tuple:
    """What needs a recompiled model: the task, the tablecloth and the distractor set."""
    return (task, perturbation.tablecloth, perturbation.distractor_names(int(seed)))


class LiveScene:
    """An env compiled once per `structure_key`; the other dimensions are re-applied in place.

    `show(p, seed)` gives the observation `make_env(task, p, seed).reset()` would give (the
    tests check this), at the cost of one reset and one render."""

    def __init__(self, task: str, perturbation: Any, seed: int, image_size: int = IMAGE_SIZE) -> None:
        self.key = structure_key(task, perturbation, seed)
        base = Perturbation(tablecloth=perturbation.tablecloth, distractors=self.key[2])
        self.env = make_env(task, base, seed=int(seed), image_size=image_size)
        self._lock = threading.Lock()

    @property
    def perturbation(self) -> Any:
        """The perturbation the scene shows now."""
        return self.env.perturbation

    def show(self, perturbation: Any, seed: int) -> Any:
        """Apply `perturbation` and reset to `seed`; returns the Observation (a perturbation
        of another `structure_key` is refused by `Env.set_perturbation`)."""
        with self._lock:
            self.env.set_perturbation(perturbation, seed)
            try:
                return self.env.reset(seed=int(seed))
            finally:
                release_gl()

    def preview(self, width: int = 384, height: int = 384) -> np.ndarray:
        """A larger render of the current scene (no sensor noise)."""
        with self._lock:
            try:
                return self.env.render(width, height)
            finally:
                release_gl()

    def describe(self) -> dict[str, Any]:
        """What the scene holds: instruction, objects by role, camera position."""
        env = self.env
        cam = env.model.camera("third_person").id
        return {"instruction": env.instruction,
                "objects": {r: sorted(n for n, rr in env.roles.items() if rr == r)
                            for r in ("target", "other", "distractor")},
                "camera_pos": np.round(env.model.cam_pos[cam], 3).tolist(),
                "tablecloth": self.key[1] or "wood (training)"}


# ----------------------------------------------------------------------------- policy runs
@dataclass
class PolicyRun:
    """One policy's rollout from the shared initial state, as stored in the results store."""

    name: str  # model name shown and stored
    checkpoint: str  # path or "expert"
    rollout: Any  # evaluate.Rollout
    row: dict[str, Any]  # the results-store row (video / trace paths relative to the store)
    episode_id: int  # id in the results store (the labelling queue lists failures)
    instruction: str
    video: Path  # the stored MP4
    maps: np.ndarray | None = None  # (T, H, W) raw Grad-CAM over the run (None: no policy)


EXPERT_PATH = EXPERT




_RUN_LOCK = threading.Lock()




def run_uid(name: str, checkpoint: str, task: str, scenario: str, seed: int,
            fields_: dict) -> str:
    """Results-store uid of an interactive run: same model, task, seed and perturbation ->
    same uid (runs are deterministic), so a repeated run is not stored twice."""
    return content_uid(name, fingerprint(checkpoint), task, scenario, seed,
                          sorted(fields_.items()))


def record_rollout(job: Job, result: Any, out_dir: str | Path) -> dict[str, Any]:
    """Trace + MP4 of an interactive run and its results-store row (evaluate's layout)."""
    return record(job, result, out_dir, keep_videos="all", extras={"interactive": True})


def run_policies(task: str, seed: int, perturbation: Any, models: dict[str, str], *,
                 scenario: str = "interactive", store_url: str | None = None,
                 out_dir: str | Path | None = None, attention_maps: bool = True,
                 ) -> list[PolicyRun]:
    """Roll out each model from the identical perturbed initial state (one env, reset to
    `seed` before each run) and store every rollout in the results store."""
    if not models:
        raise ConfigError("choose at least one policy to run")
    url = store_url or default_db_url()
    out = eval_folder(url, out_dir)
    fields_ = perturbation_fields(perturbation)
    env = rollout_env(task, perturbation, seed=int(seed))
    store = LabelStore(url)
    with _RUN_LOCK:  # cached agents keep per-episode state (the instruction)
        try:
            runs = _run_each(env, store, models, task, int(seed), scenario, fields_, out,
                             attention_maps)
        finally:
            store.close()
            env.close()
    return runs


def run_instruction_swap(task: str, seed: int, perturbation: Any, name: str, path: str,
                         other: str, **kw) -> list[PolicyRun]:
    """One policy from the identical perturbed initial state twice: under the scene's
    instruction and under `other` (the instruction swap: does it go where the text says?).
    Both runs are stored like `run_policies`' and named "<name> · <instruction>"."""
    if not str(other).strip():
        raise ConfigError("the instruction swap needs the other instruction's text")
    runs = []
    for pert in (perturbation, replace(perturbation, instruction=str(other).strip())):
        (run,) = run_policies(task, seed, pert, {name: path}, **kw)
        runs.append(replace(run, name=f"{name} · {run.instruction}"))
    return runs


def _run_each(env, store, models: dict[str, str], task: str, seed: int, scenario: str,
              fields_: dict, out: Path, attention_maps: bool) -> list[PolicyRun]:
    """Each model's rollout from reset(seed), recorded and stored (see run_policies)."""
    runs = []
    for name, path in models.items():
        agent = cached_agent(path)
        native = getattr(getattr(agent, "policy", None), "model", None)  # a NativePolicy's net
        size = getattr(getattr(native, "cfg", None), "image_size", env.cfg.image_size)
        if size != env.cfg.image_size:  # adapters resize frames themselves
            raise ConfigError(f"{name}: the checkpoint reads {size}x{size} frames but the sim "
                              f"renders {env.cfg.image_size}x{env.cfg.image_size}")
        result = rollout(env, agent, seed)
        uid = run_uid(name, path, task, scenario, seed, fields_)
        job = Job(name, path, task, scenario, 0, seed, fields_, uid)
        row = record_rollout(job, result, out)
        episode_id = store.episode_by_uid(uid) or store.add_episode(**row)
        maps = None
        if attention_maps and isinstance(agent, PolicyAgent):
            maps = rollout_maps(agent.policy, result.frames, env.instruction)
        runs.append(PolicyRun(name, path, result, row, int(episode_id), env.instruction,
                              out.parent / row["video"], maps))
    return runs


def rollout_maps(policy: Any, frames: np.ndarray, instruction: str) -> np.ndarray | None:
    """Raw Grad-CAM maps (T, H, W) of a BC policy on the frames it acted on, with the attention
    page's default target and layer (AttentionConfig()); None for a policy that names no layer
    (a plain user callable)."""
    try:
        with torch_threads(1):
            return gradcam(policy, np.asarray(frames[:-1]), instruction=instruction,
                           config=AttentionConfig())
    except AttributionUnavailable:
        return None


def side_by_side(frame_sets: Sequence[np.ndarray]) -> np.ndarray:
    """Frames (T, H, W, 3) of several runs next to each other; shorter runs hold their last
    frame."""
    n = max(len(f) for f in frame_sets)
    padded = [np.concatenate([f, np.repeat(f[-1:], n - len(f), 0)]) for f in frame_sets]
    return np.concatenate(padded, axis=2)


def run_recording(runs: Sequence[PolicyRun], control_hz: float = CONTROL_HZ) -> bytes:
    """A Rerun .rrd of the runs on one `step` timeline: camera frames, Grad-CAM overlays,
    actions, EE and object positions per policy. Open with `rerun run.rrd`."""
    import rerun as rr  # heavy: rerun

    from tap_core.attention.figures import slug  # heavy: seaborn

    rec = rr.RecordingStream("tap_perturbation")
    stream = rec.memory_recording()
    for run in runs:
        key, ro = slug(run.name), run.rollout
        scaled = None if run.maps is None else normalise_maps([run.maps], "shared")[0]
        rec.log(f"{key}/outcome", rr.TextLog(f"{run.name}: partial={ro.partial} "
                                               f"entire={ro.success}"), static=True)
        for t in range(len(ro.frames)):
            rec.set_time("step", sequence=t)
            rec.set_time("time", duration=t / control_hz)
            rec.log(f"{key}/camera", rr.Image(ro.frames[t]))
            if scaled is not None and t < len(scaled):
                rec.log(f"{key}/gradcam", rr.Image(overlay(ro.frames[t], scaled[t])))
            if t < len(ro.actions):
                for k, label in enumerate(ACTION_NAMES):
                    rec.log(f"{key}/action/{label}", rr.Scalars([float(ro.actions[t, k])]))
            rec.log(f"{key}/world/ee", rr.Points3D([ro.trace.ee_pos[t]], radii=0.006))
            pts = [ro.trace.object_pos[n][t] for n in ro.trace.object_pos]
            if pts:
                rec.log(f"{key}/world/objects", rr.Points3D(pts, radii=0.01,
                                                             labels=list(ro.trace.object_pos)))
    rec.flush()
    return stream.drain_as_bytes()


def actions_figure(runs: Sequence[PolicyRun], control_hz: float = CONTROL_HZ) -> Figure:
    """The 7 action components over time (one line per policy) and the gripper opening."""
    fig = Figure(figsize=(10.0, 3.6), layout="constrained")
    axes = fig.subplots(2, 4, sharex=True).ravel()
    for run in runs:
        acts, t = run.rollout.actions, np.arange(len(run.rollout.actions)) / control_hz
        for k, label in enumerate(ACTION_NAMES):
            axes[k].plot(t, acts[:, k], lw=1.2, label=run.name)
            axes[k].set_title(label, fontsize=8)
        opening = run.rollout.trace.gripper_opening
        axes[7].plot(np.arange(len(opening)) / control_hz, 100 * opening, lw=1.2)
    axes[7].set_title("gripper opening (cm)", fontsize=8)
    for ax in axes:
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes[4:]:
        ax.set_xlabel("time (s)", fontsize=8)
    axes[0].legend(fontsize=7)
    return fig


def policy_choices(root: Path) -> tuple[dict[str, str], list[str], str | None]:
    """Policies to run: {label: checkpoint path or "expert"}, the two default labels (the
    fixtures' TAP Stage 2 and Standard BC when present) and a note when a default is missing.

    Behaviour-cloning checkpoints of the workspace (seeded from fixtures/), then the expert."""
    expert = "scripted expert (reference)"
    found = [c for c in find_checkpoints(Path(root)) if c.stage == Stage.BEHAVIOR_CLONING]
    choices: dict[str, str] = {c.rel: str(c.path) for c in found}
    defaults = {role: entry.rel for role, entry in default_checkpoints(Path(root), found).items()
                if role in ("stage2", "bc") and entry is not None}
    choices.update(_vla_choices(Path(root)))
    choices[expert] = EXPERT_PATH
    picks = [defaults.get("stage2"), defaults.get("bc")]
    spare = [c for c in choices if c not in picks and c != expert]
    note = None
    if None in picks:
        missing = " and ".join(n for n, p in zip(("TAP Stage 2", "Standard BC"), picks,
                                                  strict=True) if p is None)
        note = (f"No fixtures' {missing} checkpoint found (a behavior_cloning checkpoint named "
                "'stage2' / 'bc' in `checkpoints/`); "
                + ("using other behaviour-cloning checkpoints of the workspace" if spare else
                   "falling back to the scripted expert") + " as the default.")
    picks = [p or (spare.pop(0) if spare else expert) for p in picks]
    return choices, picks, note


def _vla_choices(root: Path) -> dict[str, str]:
    """Qwen2.5-VL FAST folders in the workspace: {folder relative to root: absolute spec}."""
    return {rel: f"qwen_fast:{root / spec.partition(':')[2]}" for rel, spec in discover(root)
            if spec.startswith("qwen_fast:")}


def model_names(labels: Sequence[str]) -> list[str]:
    """Results-store model names for policy labels: 'expert', or the checkpoint's stem (its
    folder for `final`), made unique with a suffix."""
    names: list[str] = []
    for label in labels:
        if label.startswith("scripted expert") or label == EXPERT_PATH:
            base = EXPERT_PATH
        else:
            base = model_name(label)
        name, k = base, 2
        while name in names:
            name, k = f"{base}-{k}", k + 1
        names.append(name)
    return names


# ----------------------------------------------------------------------------- bench
PREVIEW_SEQUENCE = (
    dict(camera_azimuth=10.0), dict(camera_elevation=8.0, camera_distance=1.2),
    dict(light_intensity=0.6, light_color=(1.0, 0.8, 0.7)), dict(camera_roll=5.0),
    dict(home_offset=0.3), dict(noise_std=8.0, blur_sigma=1.0), dict(),
)
