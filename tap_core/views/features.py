"""What the Features page shows, computed: the dictionaries of a folder (`tap features train`),
per feature its reconstruction row, correlations and generality, its top-activating frames
(rendered again from the stored episodes, with the feature's map over the frame for a spatial
layer), a steered run beside the unsteered one from one state (`steered_side_by_side`, which
the Perturbation page calls on its perturbed scene) with what the steering changed (`deltas`),
and one feature on any frame (`feature_on_frame`, what the Attention page draws beside
Grad-CAM)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from tap_core.errors import ConfigError
from tap_core.evaluation.rollout import cached_agent, rollout, rollout_env
from tap_core.features import hidden
from tap_core.features.data import EpisodeFrames, cached_episode
from tap_core.features.layers import SPATIAL, capture, goals
from tap_core.features.pipeline import TOP_FRAMES
from tap_core.features.readers import NotSteerable, served_refusal
from tap_core.features.report import bundled, dictionary, tables
from tap_core.features.steer import Intervention, SteeredAgent, measures
from tap_core.features.steering_plan import checkpoint_path, policy_of
from tap_core.model import Stage, TapPolicy, frames_to_tensor
from tap_core.plotting import overlay
from tap_core.policies.base import INSTRUCTION, NEXT_OBS, exclusive
from tap_core.policies.native import NativePolicy
from tap_core.policies.qwen import QwenFastPolicy
from tap_core.policies.spec import EXPERT, NATIVE, PolicyRef
from tap_core.sim import Perturbation
from tap_core.workspace import REPO_ROOT, default_db_url, file_sha256, workspace_dir

QWEN = "qwen_fast"
MATCHED_BY_SPEC = (QWEN, "remote")  # kinds matched to their dictionaries by the spec's identity
NOT_IDENTITY = frozenset({"name", "device"})  # spec options that do not change what is computed
SHOWN = ["feature", "fires", "best_state", "r_state", "best_action", "r_action", "top_episodes",
         "top_tasks", "top_scenarios", "effective_episodes"]


def default_folder() -> Path:
    """The workspace's dictionaries (seeded from fixtures/features)."""
    return workspace_dir() / "features"


def choices(folder: str | Path) -> dict[str, list[str]]:
    """Model -> the layers with a kept dictionary the folder holds."""
    recon, _ = tables(folder)
    kept = recon[recon["kept"].astype(bool)]
    return {m: [layer for layer in g["layer"] if bundled(folder, m, layer)]
            for m, g in kept.groupby("model", sort=False)}


def reconstruction(folder: str | Path, model: str, layer: str) -> dict:
    """The kept dictionary's row of the reconstruction table."""
    recon, _ = tables(folder)
    row = recon[(recon.model == model) & (recon.layer == layer) & recon["kept"].astype(bool)]
    if row.empty:
        raise ConfigError(f"no kept dictionary for {model} / {layer}")
    return row.iloc[0].to_dict()


def feature_table(folder: str | Path, model: str, layer: str) -> pd.DataFrame:
    """A dictionary's live features, the most state-correlated first."""
    _, feats = tables(folder)
    mine = feats[(feats.model == model) & (feats.layer == layer) & (feats.fires > 0)]
    return mine.reindex(mine.r_state.abs().sort_values(ascending=False).index)[SHOWN]


def correlations(folder: str | Path, model: str, layer: str, feature: int) -> pd.DataFrame:
    """One feature's r with every quantity (state, task, action), as rows."""
    _, feats = tables(folder)
    row = feats[(feats.model == model) & (feats.layer == layer) & (feats.feature == feature)]
    if row.empty:
        raise ConfigError(f"{model} / {layer} has no feature {feature}")
    r = row.iloc[0][[c for c in feats.columns if c.startswith("r:")]].astype(float)
    return pd.DataFrame({"quantity": [c[2:] for c in r.index], "r": r.to_numpy()})


@lru_cache(maxsize=4)
def _model(folder: str, model: str, layer: str):
    """(the policy a dictionary was learned on, loaded: a NativePolicy or a qwen_fast policy,
    the dictionary). The folder is data: a spec it records is checked as a page's input (no
    code without the opt-in), and a served one is refused by name before it is reached."""
    sae, meta = dictionary(folder, model, layer)
    learned_on = meta.get("checkpoint")
    if PolicyRef.is_spec(learned_on) and not PolicyRef.parse(learned_on).is_remote:
        PolicyRef.parse(learned_on).check_trusted()
    return policy_of(learned_on), sae


def _policy(policy) -> NativePolicy | QwenFastPolicy:
    """A loaded policy; a bare TapPolicy wrapped as a NativePolicy."""
    return NativePolicy(policy) if isinstance(policy, TapPolicy) else policy


def _reads_next(policy, instruction: str, name: str | None = None) -> bool:
    """Whether the policy's goal on a frame is the next frame (Stage 1, or a policy that reads
    both and no instruction is given); ConfigError when it needs an instruction and has none."""
    if INSTRUCTION <= policy.conditioning and instruction.strip():
        return False
    if not NEXT_OBS <= policy.conditioning:
        raise ConfigError(f"{name or policy.name} reads an instruction: type one to read its "
                          "features")
    return True


def layer_rows(policy, ep, lo: int, hi: int) -> dict[str, torch.Tensor]:
    """Every layer's rows on frames lo .. hi-1 of `ep` (`frames`, `instruction`): a native
    model's four (tap_core.features.layers), a qwen_fast policy's pooled hidden state (one
    forward per frame, no generation: tap_core.features.hidden)."""
    policy = _policy(policy)
    if isinstance(policy, QwenFastPolicy):
        x, nxt, prompts = hidden.inputs(policy, ep.frames[lo:hi], ep.instruction,
                                        ep.frames[lo + 1: hi + 1])
        return {hidden.HIDDEN: hidden.pooled(policy, x, nxt, prompts)}
    model = policy.model
    return capture(model, frames_to_tensor(ep.frames[lo:hi]), goals(model, ep, lo, hi))[0]


def _upsample(grid: np.ndarray, height: int, width: int) -> np.ndarray:
    """A (h, w) grid over the frame's (height, width), each pixel its cell's value."""
    rows = np.arange(height) * grid.shape[0] // height
    cols = np.arange(width) * grid.shape[1] // width
    return grid[rows][:, cols]


def raw_feature_map(policy, sae, ep, t: int, layer: str, feature: int
                    ) -> tuple[np.ndarray | None, float]:
    """(the feature's activation over the frame's positions, upsampled to the frame (None for
    a layer that is not spatial), its activation on the frame: the largest over positions for
    a spatial layer). `policy`: a TapPolicy or a loaded policy (native, qwen_fast); `ep` holds
    `frames` (T+1, H, W, 3) and the `instruction`."""
    policy = _policy(policy)
    if not 0 <= feature < sae.cfg.n_features:
        raise ConfigError(f"feature {feature} is not one of the dictionary's "
                          f"{sae.cfg.n_features}")
    if not 0 <= t < len(ep.frames) - _reads_next(policy, ep.instruction or ""):
        raise ConfigError(f"frame {t} is not a frame of this episode (with its next one)")
    rows = layer_rows(policy, ep, t, t + 1)
    with torch.no_grad():
        z = sae.encode(rows[layer][0].float().reshape(-1, sae.cfg.d_in))[:, feature].numpy()
    if layer not in SPATIAL:
        return None, float(z[0])
    side = int(round(np.sqrt(len(z))))
    grid = z.reshape(side, side)
    return _upsample(grid, *ep.frames.shape[1:3]).astype(np.float32), float(z.max())


def feature_map(policy, sae, ep: EpisodeFrames, t: int, layer: str, feature: int
                ) -> np.ndarray | None:
    """The feature's activation over the frame's positions, upsampled to the frame and scaled
    to [0, 1] by its max (None for a layer that is not spatial)."""
    up, _ = raw_feature_map(policy, sae, ep, t, layer, feature)
    if up is None:
        return None
    return up / up.max() if up.max() > 0 else up


@dataclass
class TopFrame:
    image: np.ndarray  # the frame, with the feature's map over it for a spatial layer
    caption: str


def top_frames(folder: str | Path, model: str, layer: str, feature: int, n: int = 6,
               store: str | None = None) -> list[TopFrame]:
    """The feature's most active frames, rendered again from the results store's episodes."""
    top = pd.read_csv(Path(folder) / TOP_FRAMES)
    top = top[(top.model == model) & (top.layer == layer) & (top.feature == feature)].head(n)
    policy, sae = _model(str(folder), model, layer)
    out = []
    for _, row in top.iterrows():
        ep = cached_episode(str(row.uid), store or default_db_url(),
                            workspace_dir() / "features" / "frames")
        t = int(row.t)
        cam = feature_map(policy, sae, ep, t, layer, feature)
        image = ep.frames[t] if cam is None else overlay(ep.frames[t], cam)
        out.append(TopFrame(image, f"{ep.task} · {ep.scenario} · episode {ep.episode_id} · "
                                   f"step {t} · z={row.activation:.2f}"))
    return out


@dataclass
class SideBySide:
    """An unsteered and a steered run from one state."""

    frames: np.ndarray  # (T, H, 2W, 3): unsteered left, steered right
    measures: pd.DataFrame  # one row per run: success and the steering measures
    intervention: str
    delta: pd.DataFrame = field(default_factory=pd.DataFrame)  # `deltas(measures)`
    seed: int = 0
    first_frames: tuple[np.ndarray, ...] = ()  # each run's first policy input


DELTAS = {"success": "success (1 yes, 0 no)", "ee_vx": "ee velocity x (m/s)",
          "ee_vy": "ee velocity y (m/s)", "ee_vz": "ee velocity z (m/s)",
          "ee_speed": "ee speed (m/s)", "direction": "ee direction (deg between mean velocities)",
          "gripper": "gripper opening (m)", "gripper_v": "gripper velocity (m/s)",
          "first_close": "first gripper close (step)"}


def deltas(table: pd.DataFrame) -> pd.DataFrame:
    """What steering changed, from the measures of the unsteered run (row 0) and the steered
    one (row 1): per quantity of DELTAS their episode means and Δ = steered - unsteered; the
    direction's Δ is the angle between the two runs' mean end-effector velocities."""
    if len(table) != 2:
        raise ConfigError(f"a side by side has two runs, got {len(table)}")
    base, steered = (table.iloc[i] for i in (0, 1))
    rows = []
    for key, what in DELTAS.items():
        if key == "direction":
            v = [np.array([r.ee_vx, r.ee_vy, r.ee_vz], float) for r in (base, steered)]
            moved = np.linalg.norm(v[0]) * np.linalg.norm(v[1]) > 0
            angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(*v)), v[0] @ v[1]))
            rows.append({"quantity": what, "unsteered": np.nan, "steered": np.nan,
                         "delta": float(angle) if moved else np.nan})
            continue
        a, b = float(base[key]), float(steered[key])
        rows.append({"quantity": what, "unsteered": a, "steered": b, "delta": b - a})
    return pd.DataFrame(rows)


def steered_side_by_side(folder: str | Path, model: str, layer: str, feature: int, task: str,
                         seed: int, alpha: float = 4.0, ablate: bool = False,
                         scenario: str | Perturbation = "standard",
                         on_step: Callable[[float, str], None] | None = None,
                         policy: str | None = None, max_steps: int | None = None
                         ) -> SideBySide:
    """The model from `seed`'s initial state under `scenario` (a preset's name or the
    Perturbation a page shows), unsteered and with the feature steered (alpha x its typical
    activation) or ablated; `on_step(fraction, text)` as the two runs go. `policy`: the
    reference a page runs (a spec `steering_target` matched to `model`), loaded through the
    pages' agent cache so a large VLA is not loaded twice; by default the dictionary's own.
    `max_steps`: at most that many steps a run (default the task's limit)."""
    from tap_core.evaluation.live import side_by_side  # heavy: rerun, gradcam

    _, feats = tables(folder)
    row = feats[(feats.model == model) & (feats.layer == layer) & (feats.feature == feature)]
    if row.empty:
        raise ConfigError(f"{model} / {layer} has no feature {feature}")
    if not np.isfinite(alpha):
        raise ConfigError(f"alpha {alpha!r} is not a number")
    acting, sae = _steered_policy(folder, model, layer, policy)
    what = Intervention(layer, feature, "ablate" if ablate else "add", alpha,
                        float(row.iloc[0].typical))
    runs, rows = [], []
    env = rollout_env(task, scenario, seed=seed)  # one scene; each run resets it to seed's state
    if max_steps is not None:
        env.max_steps = min(env.max_steps, int(max_steps))
    try:
        with exclusive(acting):  # a cached policy's hooks see this run's forwards only
            for i, (name, w) in enumerate((("unsteered", None), (what.name, what))):
                tick = None if on_step is None else (
                    lambda t, n, i=i, name=name: on_step((i + (t + 1) / n) / 2,
                                                         f"{name}: step {t + 1} of at most {n}"))
                agent = SteeredAgent(acting, {layer: sae}, w)
                result = rollout(env, agent, seed, on_step=tick)
                runs.append(result.frames)
                rows.append({"run": name, "success": bool(result.success),
                             "steps": len(result.actions),
                             **measures(np.array(agent.log), result.actions)})
    finally:
        env.close()
    table = pd.DataFrame(rows)
    return SideBySide(side_by_side(runs), table, what.name, deltas(table), seed,
                      tuple(r[0] for r in runs))


def _steered_policy(folder: str | Path, model: str, layer: str, ref: str | None):
    """(the policy a side by side steers, the dictionary); a served dictionary refused by
    name (NotSteerable), a policy that acts towards a goal frame refused by name."""
    if ref is not None and steering_target(ref, folder)[0] != model:
        raise ConfigError(f"{ref} is not the policy the dictionaries of {model} were learned on")
    refused = steering_refusal(ref) if ref is not None else None
    if refused is not None:
        raise refused
    if ref is not None and PolicyRef.parse(ref).kind == QWEN:  # the page's own loaded copy
        acting, sae = cached_agent(ref).policy, dictionary(folder, model, layer)[0]
    else:
        acting, sae = _model(str(folder), model, layer)
    if isinstance(acting, NativePolicy) and acting.model.stage == Stage.INVERSE_DYNAMICS:
        raise ConfigError(f"{model} is a Stage 1 policy: it acts towards a goal frame o_t+1, "
                          "which a closed-loop run has none of; steer a Stage 2 or BC policy")
    if not INSTRUCTION <= acting.conditioning:
        raise ConfigError(f"{model} acts towards a goal frame o_t+1 (it reads no instruction), "
                          "which a closed-loop run has none of")
    return acting, sae


def steering_refusal(ref: str) -> NotSteerable | None:
    """Why a policy whose dictionaries are matched is still not steered here: a served one's
    weights are in another process (`served_refusal`); None for any other."""
    parsed = PolicyRef.parse(ref)
    return served_refusal(parsed.target, parsed.path) if parsed.is_remote else None


def steering_target(ref: str, folder: str | Path) -> tuple[str | None, str]:
    """(the model whose dictionaries the folder holds for the policy `ref` names, else None;
    why, in one line). A dictionary belongs to one policy: a native checkpoint is matched by
    its weights' bytes (the workspace's copy of a fixture checkpoint finds the fixture's
    dictionaries), a `qwen_fast:` folder or a served policy by its spec's identity (`identity`),
    never by a name typed."""
    try:
        parsed = PolicyRef.parse(ref)
    except ConfigError as err:
        return None, str(err)
    if parsed.kind == EXPERT:
        return None, ("the scripted expert has no network to steer: only native TAP policies "
                      "(Stage 2, BC) have the hooks steering needs")
    if parsed.kind not in (NATIVE, *MATCHED_BY_SPEC):
        return None, (f"a {parsed.kind} policy is not a native TAP policy: only Stage 1, Stage "
                      "2 and BC checkpoints and qwen_fast: folders have the hooks steering "
                      "needs")
    if parsed.kind == NATIVE:
        path = Path(parsed.path)
        path = path if path.suffix == ".safetensors" else path.with_name(path.name + ".safetensors")
        if not path.is_file():
            return None, f"{path}: no checkpoint here"
        mine, named = _digest(str(path), path.stat().st_mtime), path.name
    else:
        mine, named = identity(parsed), str(parsed)
        if mine is None:
            return None, f"{parsed.path}: no model folder here"
    try:
        learned = _learned_on(str(folder))
    except ConfigError:
        return None, (f"{folder} holds no dictionaries: learn them with `tap features train "
                      f"--out {folder}`")
    for m, on in learned.items():
        if _identity_of(on) == mine:
            return m, f"the dictionaries of {m} (learned on {on})"
    return None, (f"no dictionary in {folder} was learned on {named}: learn one with "
                  "`tap features train --models NAME=PATH`")


def identity(ref: PolicyRef) -> str | None:
    """What identifies a `qwen_fast:` or served policy for its dictionaries: the fingerprint
    (PolicyRef.fingerprint, the forecast's cache key) of its spec with the folder's path made
    absolute (as written, else under the repository) and the options that change nothing it
    computes (NOT_IDENTITY: its name, its device) left out; None when the folder is missing."""
    path = ref.path
    if ref.kind == QWEN:
        found = [p for p in (Path(path), REPO_ROOT / path) if p.is_dir()]
        if not found:
            return None
        path = str(found[0].resolve())
    options = {k: v for k, v in ref.options.items() if k not in NOT_IDENTITY}
    try:
        return replace(ref, path=path, options=options).fingerprint()
    except (ConfigError, OSError):
        return None


def _identity_of(learned_on: str) -> str | None:
    """The identity of what a dictionary records it was learned on (a native checkpoint's
    bytes, else its spec's `identity`)."""
    try:
        ref = PolicyRef.parse(learned_on)
        if ref.kind != NATIVE:
            return identity(ref)
        path = checkpoint_path(ref.path)
    except ConfigError:
        return None
    return _digest(str(path), path.stat().st_mtime)


def _learned_on(folder: str) -> dict[str, str]:
    """Model -> what its kept dictionaries were learned on, as recorded (the first bundled
    one's checkpoint or policy spec)."""
    out = {}
    for m, layers in choices(folder).items():
        for layer in layers:
            try:
                on = dictionary(folder, m, layer)[1].get("checkpoint")
            except ConfigError:
                continue
            if on:
                out[m] = str(on)
                break
    return out


@lru_cache(maxsize=64)
def _digest(path: str, mtime: float) -> str:
    return file_sha256(Path(path))


@dataclass
class FeatureOnFrame:
    """One feature on one frame: its map (raw activations over the frame; None for a layer that
    is not spatial), its activation (the largest over positions for a spatial layer), its
    typical activation when active, and its label."""

    map: np.ndarray | None
    activation: float
    typical: float
    label: str


@dataclass
class Frames:
    """The frames a feature is read on ((T+1, H, W, 3) uint8) and the instruction they go
    with (Stage 2 / BC); what `raw_feature_map` reads of an episode."""

    frames: np.ndarray
    instruction: str


def feature_on_frame(folder: str | Path, model: str, layer: str, feature: int,
                     frames: np.ndarray, t: int, instruction: str) -> FeatureOnFrame:
    """The feature of the kept dictionary (model, layer) on frame t of `frames`."""
    table = feature_table(folder, model, layer)
    if not (table.feature == feature).any():
        raise ConfigError(f"{model} / {layer} has no live feature {feature}")
    policy, sae = _model(str(folder), model, layer)
    _reads_next(policy, instruction, model)  # named when it needs an instruction and has none
    up, z = raw_feature_map(policy, sae, Frames(np.asarray(frames), instruction), t, layer,
                            feature)
    _, feats = tables(folder)
    typical = feats[(feats.model == model) & (feats.layer == layer)
                    & (feats.feature == feature)].iloc[0].typical
    return FeatureOnFrame(up, z, float(typical), feature_label(table, feature))


def feature_maps(folder: str | Path, model: str, layer: str, feature: int,
                 frames: np.ndarray, instruction: str) -> np.ndarray:
    """The feature's raw map (T, H, W) on every frame of an episode that has a next frame: what
    its 'shared' colour scale (the 99th percentile over the episode, as the Grad-CAM maps
    beside it) is taken of."""
    if layer not in SPATIAL:
        raise ConfigError(f"{layer} is not spatial: its features have no map")
    policy, sae = _model(str(folder), model, layer)
    if not 0 <= feature < sae.cfg.n_features:
        raise ConfigError(f"feature {feature} is not one of the dictionary's "
                          f"{sae.cfg.n_features}")
    ep, n = Frames(np.asarray(frames), instruction), len(frames) - 1
    if n < 1:
        raise ConfigError("an episode of one frame has no frame with a next one")
    rows = layer_rows(policy, ep, 0, n)
    with torch.no_grad():
        z = sae.encode(rows[layer].reshape(-1, sae.cfg.d_in).float())[:, feature].numpy()
    side = int(round(np.sqrt(z.size // n)))
    return np.stack([_upsample(g, *ep.frames.shape[1:3])
                     for g in z.reshape(n, side, side)]).astype(np.float32)


def feature_label(table: pd.DataFrame, feature: int) -> str:
    """How the feature picker names a feature: its number, best quantity and generality."""
    row = table[table.feature == feature].iloc[0]
    return (f"#{feature} · {row.best_state} r={row.r_state:+.2f} · "
            f"{row.best_action} r={row.r_action:+.2f} · {row.top_episodes} episodes")


def generality(table: pd.DataFrame, feature: int) -> pd.DataFrame:
    """A feature's generality figures as (what, value) rows."""
    row = table[table.feature == feature].iloc[0]
    names = {"fires": "share of frames it fires on", "top_episodes": "episodes in its top 50",
             "top_tasks": "tasks in its top 50", "top_scenarios": "scenarios in its top 50",
             "effective_episodes": "effective episodes of its activation"}
    return pd.DataFrame({"what": list(names.values()),
                         "value": [f"{float(row[k]):.3g}" for k in names]})
