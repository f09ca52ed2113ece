"""Perturbation testing: live scenes, side-by-side policy runs and robustness sweeps.

- `parse_sweep("camera.azimuth=-30:30:10")` turns a grid over one perturbation dimension into
  evaluation scenarios (`EvalConfig.overrides`), one per grid point, named `dim=value`.
- `run_sweep(cfg, executor)` runs the trials not yet in the results store: `LocalExecutor`
  (evaluate's local process pool, the default) or `RayExecutor(address)` (one Ray task per
  trial). Finished trials are stored as they complete, so a cancelled sweep resumes.
  `SweepTask` runs a sweep in a background thread for the app (progress, cancel).
- `robustness_curve` / `curve_figure`: success against perturbation strength per model with
  Wilson 95% intervals; `scenario_table`: the paper's real-world layout (scenario x model).
- `LiveScene`: one compiled env per (task, tablecloth, distractor set); camera, lighting,
  home offset, noise and instruction are re-applied in place, so a control change costs a
  reset and a render (see `bench`: perturb.preview_ms).
- `run_policies`: two (or more) policies from the identical perturbed initial state, each
  rollout stored like an evaluation episode (video + trace, so a failure enters the labelling
  queue), with Grad-CAM over time, a side-by-side MP4 and a Rerun recording.
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from tap_core.analysis import evaluate as ev
from tap_core.errors import ConfigError, TapError
from tap_core.video import mp4_bytes

# ----------------------------------------------------------------------------- sweep specs
# dotted sweep name -> (Perturbation field, value type)
SWEEP_DIMENSIONS: dict[str, tuple[str, type]] = {
    "camera.azimuth": ("camera_azimuth", float),
    "camera.elevation": ("camera_elevation", float),
    "camera.distance": ("camera_distance", float),
    "camera.roll": ("camera_roll", float),
    "initial_state.offset": ("home_offset", float),
    "distractors.count": ("distractor_count", int),
    "lighting.intensity": ("light_intensity", float),
    "sensor.noise": ("noise_std", float),
    "sensor.blur": ("blur_sigma", float),
}
MAX_POINTS = 41
_LEVEL_SUFFIX = ".level"


def sweep_dimensions() -> list[str]:
    """Every name `parse_sweep` accepts: the dotted fields and `<dimension>.level` (1-5)."""
    from tap_core.sim.perturb import LEVEL_DIMENSIONS

    return [*SWEEP_DIMENSIONS, *(f"{d}{_LEVEL_SUFFIX}" for d in LEVEL_DIMENSIONS)]


def perturbation_fields(p: Any) -> dict[str, Any]:
    """The fields of a Perturbation that differ from the standard scene: `Perturbation(**f)`
    rebuilds it, and the results store keeps them as JSON (tuples become lists)."""
    from tap_core.sim.perturb import Perturbation

    base = asdict(Perturbation())
    return {k: v for k, v in asdict(p).items() if v != base[k]}


def _numbers(dim: str, text: str) -> list[float]:
    try:
        values = [float(x) for x in re.split(r"[:,]", text) if x.strip()]
    except ValueError:
        values = []
    if not values or not np.isfinite(values).all():
        raise ConfigError(f"sweep {dim}={text!r}: give START:STOP:STEP (e.g. -30:30:10) or a "
                          "comma-separated list of numbers")
    return values


def _grid_values(dim: str, text: str, kind: type) -> list[float]:
    """The values of `START:STOP[:STEP]` (STOP included) or `V1,V2,...`."""
    numbers = _numbers(dim, text)
    if ":" in text:
        if "," in text or len(numbers) not in (2, 3):
            raise ConfigError(f"sweep {dim}={text!r}: a range is START:STOP or START:STOP:STEP")
        start, stop, step = numbers[0], numbers[1], numbers[2] if len(numbers) == 3 else 1.0
        if step == 0:
            raise ConfigError(f"sweep {dim}={text}: the step must not be 0")
        count = int(np.floor((stop - start) / step + 1e-9)) + 1
        if count < 1:
            raise ConfigError(f"sweep {dim}={text}: a step of {step:g} never goes from "
                              f"{start:g} to {stop:g}")
        numbers = [start + i * step for i in range(min(count, MAX_POINTS + 1))]
    if len(numbers) > MAX_POINTS:
        raise ConfigError(f"sweep {dim}={text} has more than {MAX_POINTS} points; use a larger "
                          "step")
    if kind is int and any(v != round(v) for v in numbers):
        raise ConfigError(f"sweep {dim} takes whole numbers, got {numbers}")
    return [int(round(v)) if kind is int else round(v, 9) for v in numbers]


def parse_sweep(spec: str) -> dict[str, dict[str, Any]]:
    """`DIM=START:STOP:STEP` (or `DIM=V1,V2`) -> {scenario name: Perturbation fields}.

    Scenario names are `DIM=value` (e.g. `camera.azimuth=-30`), so results stored under them
    read back as points of the curve (`sweep_point`). Every point is validated by building
    its Perturbation; a bad spec raises ConfigError naming the value and what is allowed."""
    from tap_core.sim.perturb import Perturbation, level_perturbation

    if not isinstance(spec, str) or "=" not in spec:
        raise ConfigError(f"sweep {spec!r}: write DIM=START:STOP:STEP, e.g. "
                          f"camera.azimuth=-30:30:10; DIM is one of {', '.join(sweep_dimensions())}")
    dim, text = (s.strip() for s in spec.split("=", 1))
    if dim not in sweep_dimensions():
        raise ConfigError(f"unknown sweep dimension {dim!r}; allowed: "
                          f"{', '.join(sweep_dimensions())}")
    level = dim.endswith(_LEVEL_SUFFIX)
    values = _grid_values(dim, text, int if level else SWEEP_DIMENSIONS[dim][1])
    out: dict[str, dict[str, Any]] = {}
    for v in values:
        try:
            if level:
                p = level_perturbation(dim[: -len(_LEVEL_SUFFIX)], int(v))
            else:
                p = Perturbation(**{SWEEP_DIMENSIONS[dim][0]: v})
        except TapError as err:
            raise ConfigError(f"sweep {dim}={v:g}: {err}") from None
        out[f"{dim}={v:g}"] = perturbation_fields(p)
    if len(out) != len(values):
        raise ConfigError(f"sweep {dim}={text} repeats a value")
    return out


def sweep_point(scenario: str) -> tuple[str, float] | None:
    """(dimension, strength) of a sweep scenario name, or None for a preset scenario."""
    dim, _, value = str(scenario).partition("=")
    if dim not in sweep_dimensions():
        return None
    try:
        return dim, float(value)
    except ValueError:
        return None


# ----------------------------------------------------------------------------- executors
class Executor(Protocol):
    """Runs an evaluation's missing trials and stores them; returns every row of `cfg`."""

    def evaluate(self, cfg: ev.EvalConfig, progress: bool,
                 on_progress: Callable[[int, int], None] | None,
                 should_stop: Callable[[], bool] | None) -> pd.DataFrame: ...


class LocalExecutor:
    """Trials in local worker processes (`cfg.workers`): evaluate's own process pool (with one
    worker, evaluate runs them in this thread)."""

    def evaluate(self, cfg: ev.EvalConfig, progress: bool = True,
                 on_progress: Callable[[int, int], None] | None = None,
                 should_stop: Callable[[], bool] | None = None) -> pd.DataFrame:
        """evaluate(cfg): the missing trials in `cfg.workers` processes."""
        try:
            return ev.evaluate(cfg, progress=progress, on_progress=on_progress,
                               should_stop=should_stop)
        finally:
            release_gl()  # in-process trials leave a cached env's context current here


def _ray_trial(job: ev.Job, out_dir: str, keep_videos: str) -> dict[str, Any]:
    """One trial inside a Ray worker (agents and envs stay cached per worker process)."""
    ev._init_worker()
    return ev.run_job(job, out_dir, keep_videos)


@dataclass
class RayExecutor:
    """One Ray task per trial on the cluster at `address` ("local" starts one here, "auto"
    joins a running one). Videos and traces are written where the worker runs: on a real
    cluster, point `video_dir` at a shared filesystem."""

    address: str = "local"  # ray.init address
    num_cpus: float = 1.0  # CPUs reserved per trial

    def evaluate(self, cfg: ev.EvalConfig, progress: bool = True,
                 on_progress: Callable[[int, int], None] | None = None,
                 should_stop: Callable[[], bool] | None = None) -> pd.DataFrame:
        """The missing trials as Ray tasks; each row is stored as its task finishes."""
        try:
            import ray
        except ImportError:
            raise ConfigError("Ray is not installed: pip install 'tap-workbench[ray]' (or "
                              "drop --ray to use local processes)") from None

        ray.init(address=self.address, ignore_reinit_error=True, log_to_driver=False)
        remote = ray.remote(num_cpus=self.num_cpus)(_ray_trial)

        def execute(todo, out_dir, cfg, should_stop):
            pending = [remote.remote(j, out_dir, cfg.keep_videos) for j in todo]
            while pending:
                if should_stop and should_stop():
                    for ref in pending:
                        ray.cancel(ref)
                    return
                ready, pending = ray.wait(pending, num_returns=1, timeout=0.5)
                yield from (ray.get(ref) for ref in ready)

        return ev.evaluate(cfg, progress=progress, on_progress=on_progress,
                           should_stop=should_stop, execute=execute)


def run_sweep(cfg: ev.EvalConfig, executor: Executor | None = None, progress: bool = True,
              on_progress: Callable[[int, int], None] | None = None,
              should_stop: Callable[[], bool] | None = None) -> pd.DataFrame:
    """Run the sweep's (or protocol's) missing trials with `executor` (default: local
    processes); returns every stored row of the config."""
    return (executor or LocalExecutor()).evaluate(cfg, progress, on_progress, should_stop)


def evaluate_with_ray(cfg: ev.EvalConfig, address: str, progress: bool = True) -> pd.DataFrame:
    """`tap evaluate --ray ADDRESS`: the same evaluation as Ray tasks per trial."""
    return run_sweep(cfg, RayExecutor(address), progress=progress)


def stored_rows(cfg: ev.EvalConfig) -> pd.DataFrame:
    """The rows of `cfg` already in its results store (nothing is run)."""
    from tap_core.analysis.labels import LabelStore
    from tap_core.workspace import default_db_url

    store = LabelStore(cfg.store_url or default_db_url())
    try:
        return ev.rows_of(store, ev.plan_jobs(cfg))
    finally:
        store.close()


class SweepTask:
    """A sweep running in a background thread: progress, cancel, result or error message.

    The thread only drives the executor (whose trials run in worker processes); the page
    polls `done` / `total` and calls `cancel()`, which stops after the trials in flight (with
    several local workers evaluate hands each one batches of 5 trials, so progress and
    cancellation move in batches)."""

    def __init__(self, cfg: ev.EvalConfig, executor: Executor | None = None) -> None:
        self.cfg, self.executor = cfg, executor
        self.total = len(ev.plan_jobs(cfg))
        self.done = 0
        self.result: pd.DataFrame | None = None
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="tap-sweep")

    def start(self) -> SweepTask:
        """Start the background thread; returns self."""
        self._thread.start()
        return self

    def _progress(self, done: int, total: int) -> None:
        self.done, self.total = done, total

    def _run(self) -> None:
        try:
            self.done = len(stored_rows(self.cfg))  # a resumed sweep starts where it stopped
            self.result = run_sweep(self.cfg, self.executor, progress=False,
                                    on_progress=self._progress, should_stop=self._stop.is_set)
            self.done = len(self.result)
        except TapError as err:
            self.error = str(err)
        except Exception as err:  # a worker crash: report it, keep what was stored
            self.error = f"the sweep stopped: {type(err).__name__}: {err}"

    def cancel(self) -> None:
        """Ask the sweep to stop once the trials in flight are stored."""
        self._stop.set()

    @property
    def cancelled(self) -> bool:
        """Whether cancel() was called."""
        return self._stop.is_set()

    @property
    def running(self) -> bool:
        """Whether the background thread is still working."""
        return self._thread.is_alive()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the sweep ends (True) or the timeout passes (False)."""
        self._thread.join(timeout)
        return not self._thread.is_alive()


# ----------------------------------------------------------------------------- curves, tables
def robustness_curve(df: pd.DataFrame, column: str = "success") -> pd.DataFrame:
    """Success (percent) with Wilson 95% interval per (dimension, strength, task, model)."""
    cols = ["dimension", "strength", "task", "model", "rate", "ci_low", "ci_high",
            "successes", "trials"]
    if df is None or not len(df):
        return pd.DataFrame(columns=cols)
    points = [sweep_point(s) for s in df["scenario"]]
    keep = np.array([p is not None for p in points])
    if not keep.any():
        return pd.DataFrame(columns=cols)
    part = df[keep].assign(dimension=[p[0] for p in points if p],
                           strength=[p[1] for p in points if p])
    table = ev.rate_table(part, ["dimension", "strength", "task", "model"], column)
    return table.sort_values(["dimension", "task", "model", "strength"]).reset_index(drop=True)[
        cols]


def curve_figure(curve: pd.DataFrame, title: str = "") -> Figure:
    """One panel per (dimension, task): a line per model with its Wilson 95% band."""
    import seaborn as sns

    if curve.empty:
        raise ConfigError("no sweep results to plot: run a grid sweep first")
    panels = list(dict.fromkeys(zip(curve["dimension"], curve["task"], strict=True)))
    models = list(dict.fromkeys(curve["model"]))
    colours = dict(zip(models, sns.color_palette("colorblind", len(models)), strict=True))
    fig = Figure(figsize=(4.2 * len(panels), 3.2), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (dim, task) in zip(axes, panels, strict=True):
        sub = curve[(curve["dimension"] == dim) & (curve["task"] == task)]
        for model in models:
            m = sub[sub["model"] == model].sort_values("strength")
            if m.empty:
                continue
            n = int(m["trials"].min())
            ax.plot(m["strength"], m["rate"], marker="o", color=colours[model],
                    label=f"{model} (n={n}/point)")
            ax.fill_between(m["strength"], m["ci_low"], m["ci_high"], color=colours[model],
                            alpha=0.18, lw=0)
        ax.set_xlabel(dim)
        ax.set_ylabel("success (entire), %")
        ax.set_ylim(-3, 103)
        ax.set_title(task, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def scenario_table(df: pd.DataFrame, column: str = "success") -> pd.DataFrame:
    """The paper's real-world layout: rows (task, scenario) in protocol order plus an average
    row per task, a column per model with 'rate [Wilson low, high] (n)'."""
    if df is None or not len(df):
        return pd.DataFrame()
    table = ev.rate_table(df, ["task", "scenario", "model"], column)
    order = {s: i for i, s in enumerate(ev.PAPER_SCENARIOS)}
    table["cell"] = [f"{r:.0f} [{lo:.0f}, {hi:.0f}] (n={n})" for r, lo, hi, n in
                     zip(table.rate, table.ci_low, table.ci_high, table.trials, strict=True)]
    wide = table.pivot(index=["task", "scenario"], columns="model", values="cell")
    means = table.groupby(["task", "model"])["rate"].mean().unstack("model")
    rows = []
    for task in dict.fromkeys(table["task"]):
        part = wide.loc[task]
        part = part.loc[sorted(part.index, key=lambda s: (order.get(s, len(order)), s))]
        rows += [{"task": task, "scenario": s, **part.loc[s].to_dict()} for s in part.index]
        rows.append({"task": task, "scenario": "average",
                     **{m: f"{v:.0f}" for m, v in means.loc[task].items()}})
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------- live scenes
def structure_key(task: str, perturbation: Any, seed: int) -> tuple:
    """What needs a recompiled model: the task, the tablecloth and the distractor set."""
    return (task, perturbation.tablecloth, perturbation.distractor_names(int(seed)))


def release_gl() -> None:
    """Unbind this thread's EGL context: a cached scene is rendered from whichever thread runs
    the next Streamlit rerun, and EGL refuses a context still current on another thread."""
    if os.environ.get("MUJOCO_GL", "").lower() != "egl":
        return
    from mujoco import egl
    from OpenGL import EGL

    if egl.EGL_DISPLAY is not None:
        EGL.eglMakeCurrent(egl.EGL_DISPLAY, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE,
                           EGL.EGL_NO_CONTEXT)


class LiveScene:
    """An env compiled once per `structure_key`; the other dimensions are re-applied in place.

    `show(p, seed)` gives the observation `make_env(task, p, seed).reset()` would give (the
    tests check this), at the cost of one reset and one render."""

    def __init__(self, task: str, perturbation: Any, seed: int, image_size: int = 128) -> None:
        from tap_core.sim import Perturbation, make_env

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


EXPERT_PATH = ev.EXPERT
_AGENTS: dict[tuple[str, float], Any] = {}
_RUN_LOCK = threading.Lock()


def _agent(path: str) -> Any:
    """An agent per checkpoint file version (the expert is rebuilt per reset anyway)."""
    stamp = 0.0 if path == ev.EXPERT else Path(path).with_suffix(".safetensors").stat().st_mtime
    if (path, stamp) not in _AGENTS:
        _AGENTS[(path, stamp)] = ev.make_agent(path)
    return _AGENTS[(path, stamp)]


def run_uid(name: str, checkpoint: str, task: str, scenario: str, seed: int,
            fields_: dict) -> str:
    """Results-store uid of an interactive run: same model, task, seed and perturbation ->
    same uid (runs are deterministic), so a repeated run is not stored twice."""
    return ev.content_uid(name, ev._fingerprint(checkpoint), task, scenario, seed,
                          sorted(fields_.items()))


def record_rollout(job: ev.Job, result: Any, out_dir: str | Path) -> dict[str, Any]:
    """Trace + MP4 of an interactive run and its results-store row (evaluate's layout)."""
    return ev.record(job, result, out_dir, keep_videos="all", extras={"interactive": True})


def run_policies(task: str, seed: int, perturbation: Any, models: dict[str, str], *,
                 scenario: str = "interactive", store_url: str | None = None,
                 out_dir: str | Path | None = None, attention_maps: bool = True,
                 ) -> list[PolicyRun]:
    """Roll out each model from the identical perturbed initial state (one env, reset to
    `seed` before each run) and store every rollout in the results store."""
    from tap_core.analysis.labels import LabelStore
    from tap_core.sim import make_env
    from tap_core.workspace import default_db_url, workspace_dir

    if not models:
        raise ConfigError("choose at least one policy to run")
    url = store_url or default_db_url()
    out = Path(out_dir or ev._store_folder(url) or workspace_dir() / "eval")
    fields_ = perturbation_fields(perturbation)
    env = make_env(task, perturbation, seed=int(seed))
    store = LabelStore(url)
    with _RUN_LOCK:  # cached agents keep per-episode state (the instruction)
        try:
            runs = _run_each(env, store, models, task, int(seed), scenario, fields_, out,
                             attention_maps)
        finally:
            store.close()
            env.close()
    return runs


def _run_each(env, store, models: dict[str, str], task: str, seed: int, scenario: str,
              fields_: dict, out: Path, attention_maps: bool) -> list[PolicyRun]:
    """Each model's rollout from reset(seed), recorded and stored (see run_policies)."""
    runs = []
    for name, path in models.items():
        agent = _agent(path)
        size = getattr(getattr(agent, "policy", None), "cfg", env.cfg).image_size
        if size != env.cfg.image_size:
            raise ConfigError(f"{name}: the checkpoint reads {size}x{size} frames but the sim "
                              f"renders {env.cfg.image_size}x{env.cfg.image_size}")
        result = ev.rollout(env, agent, seed)
        uid = run_uid(name, path, task, scenario, seed, fields_)
        job = ev.Job(name, path, task, scenario, 0, seed, fields_, uid)
        row = record_rollout(job, result, out)
        episode_id = store.episode_by_uid(uid) or store.add_episode(**row)
        maps = None
        if attention_maps and isinstance(agent, ev.PolicyAgent):
            maps = rollout_maps(agent.policy, result.frames, env.instruction)
        runs.append(PolicyRun(name, path, result, row, int(episode_id), env.instruction,
                              out.parent / row["video"], maps))
    return runs


def rollout_maps(policy: Any, frames: np.ndarray, instruction: str) -> np.ndarray:
    """Raw Grad-CAM maps (T, H, W) of a BC policy on the frames it acted on."""
    from tap_core.analysis import attention

    with attention.torch_threads(1):
        return attention.gradcam(policy, np.asarray(frames[:-1]), instruction=instruction)


def side_by_side(frame_sets: Sequence[np.ndarray]) -> np.ndarray:
    """Frames (T, H, W, 3) of several runs next to each other; shorter runs hold their last
    frame."""
    n = max(len(f) for f in frame_sets)
    padded = [np.concatenate([f, np.repeat(f[-1:], n - len(f), 0)]) for f in frame_sets]
    return np.concatenate(padded, axis=2)


def run_recording(runs: Sequence[PolicyRun], control_hz: float = 5.0) -> bytes:
    """A Rerun .rrd of the runs on one `step` timeline: camera frames, Grad-CAM overlays,
    actions, EE and object positions per policy. Open with `rerun run.rrd`."""
    import rerun as rr

    from tap_core.analysis import attention
    from tap_core.analysis.figures import ACTION_NAMES, _slug, overlay

    rec = rr.RecordingStream("tap_perturbation")
    stream = rec.memory_recording()
    for run in runs:
        slug, ro = _slug(run.name), run.rollout
        scaled = None if run.maps is None else attention.normalise_maps([run.maps], "shared")[0]
        rec.log(f"{slug}/outcome", rr.TextLog(f"{run.name}: partial={ro.partial} "
                                               f"entire={ro.success}"), static=True)
        for t in range(len(ro.frames)):
            rec.set_time("step", sequence=t)
            rec.set_time("time", duration=t / control_hz)
            rec.log(f"{slug}/camera", rr.Image(ro.frames[t]))
            if scaled is not None and t < len(scaled):
                rec.log(f"{slug}/gradcam", rr.Image(overlay(ro.frames[t], scaled[t])))
            if t < len(ro.actions):
                for k, label in enumerate(ACTION_NAMES):
                    rec.log(f"{slug}/action/{label}", rr.Scalars([float(ro.actions[t, k])]))
            rec.log(f"{slug}/world/ee", rr.Points3D([ro.trace.ee_pos[t]], radii=0.006))
            pts = [ro.trace.object_pos[n][t] for n in ro.trace.object_pos]
            if pts:
                rec.log(f"{slug}/world/objects", rr.Points3D(pts, radii=0.01,
                                                             labels=list(ro.trace.object_pos)))
    rec.flush()
    return stream.drain_as_bytes()


def actions_figure(runs: Sequence[PolicyRun], control_hz: float = 5.0) -> Figure:
    """The 7 action components over time (one line per policy) and the gripper opening."""
    from tap_core.analysis.figures import ACTION_NAMES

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
    from tap_core.analysis.attention import default_checkpoints, find_checkpoints

    expert = "scripted expert (reference)"
    found = [c for c in find_checkpoints(Path(root)) if c.stage == "behavior_cloning"]
    choices: dict[str, str] = {c.rel: str(c.path) for c in found}
    defaults = {role: entry.rel for role, entry in default_checkpoints(Path(root), found).items()
                if role in ("stage2", "bc") and entry is not None}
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


def model_names(labels: Sequence[str]) -> list[str]:
    """Results-store model names for policy labels: 'expert', or the checkpoint's stem (its
    folder for `final`), made unique with a suffix."""
    names: list[str] = []
    for label in labels:
        if label.startswith("scripted expert") or label == EXPERT_PATH:
            base = EXPERT_PATH
        else:
            base = ev.model_name(label)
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


def bench(args: argparse.Namespace) -> dict[str, float]:
    """perturb.preview_ms: apply a perturbation (camera / lighting / home / noise) to the live
    scene, reset and render the 128x128 observation and a 384x384 preview (target <= 50 ms);
    perturb.rebuild_ms: the same after a tablecloth change (recompile);
    perturb.sweep_episodes_per_min: a 3-point camera.azimuth sweep with `--workers`."""
    from tap_core.sim import Perturbation
    from tap_core.workspace import workspace_dir

    task = "put_carrot_on_plate"
    scene = LiveScene(task, Perturbation(), 0)
    scene.show(Perturbation(), 0)
    scene.preview()
    rounds = 5 if args.quick else 20
    times = []
    for i in range(rounds * len(PREVIEW_SEQUENCE)):
        p = Perturbation(**PREVIEW_SEQUENCE[i % len(PREVIEW_SEQUENCE)])
        t0 = time.perf_counter()
        scene.show(p, i % 7)
        scene.preview()
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    cloth = Perturbation(tablecloth="red_checker")
    LiveScene(task, cloth, 0).show(cloth, 0)
    rebuild = time.perf_counter() - t0
    ckpt = ev._bench_checkpoint(workspace_dir())
    trials = args.workers * (1 if args.quick else 2)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = ev.EvalConfig(models={"bench": ckpt or ev.EXPERT}, tasks=["push_pumpkin_left"],
                            scenarios=list(parse_sweep("camera.azimuth=-10:10:10")),
                            overrides=parse_sweep("camera.azimuth=-10:10:10"), trials=trials,
                            workers=args.workers, store_url=f"sqlite:///{tmp}/bench.db",
                            video_dir=tmp, keep_videos="none")
        t0 = time.perf_counter()
        df = run_sweep(cfg, progress=False)
        minutes = (time.perf_counter() - t0) / 60
    return {"perturb.preview_ms": 1e3 * float(np.median(times)),
            "perturb.preview_p90_ms": 1e3 * float(np.percentile(times, 90)),
            "perturb.rebuild_ms": 1e3 * rebuild,
            "perturb.sweep_episodes_per_min": len(df) / minutes,
            "perturb.sweep_workers": float(args.workers),
            "perturb.sweep_uses_checkpoint": float(ckpt is not None)}


__all__ = [
    "SWEEP_DIMENSIONS", "sweep_dimensions", "perturbation_fields", "parse_sweep", "sweep_point",
    "Executor", "LocalExecutor", "RayExecutor", "run_sweep", "evaluate_with_ray", "stored_rows",
    "SweepTask", "robustness_curve", "curve_figure", "scenario_table", "structure_key",
    "release_gl", "LiveScene", "PolicyRun", "run_uid", "record_rollout", "run_policies", "rollout_maps",
    "side_by_side", "mp4_bytes", "run_recording", "actions_figure", "policy_choices", "model_names",
    "bench",
]
