"""What the Attention page shows, computed: its three columns and their titles, the checkpoints
and episodes it offers, the frame it opens on, the tables and captions beside its maps, and the
figures it exports. The page asks its widgets and calls these."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from tap_core import checkpoint, policies
from tap_core.attention import occlusion, probes
from tap_core.attention.figures import CLAIM_REGIONS, attention_grid, grid_rows
from tap_core.attention.gradcam import (
    TARGETS,
    AttentionConfig,
    attend,
    frame_inputs,
    gradcam,
    normalise_maps,
    percentile_scale,
)
from tap_core.attention.regions import (
    approach_frame,
    chance_levels,
    frame_masses,
    map_shift,
    measure_episodes,
    peak_categories,
    summarize_masses,
)
from tap_core.attention.sanity import cascade, deletion_curve, parameter_randomisation
from tap_core.checkpoint import ROLES, CheckpointEntry, default_checkpoints, find_checkpoints
from tap_core.data.episode import Episode, list_episodes, read_episode, read_meta
from tap_core.inventory import ID_COLUMN, stage1_quality
from tap_core.parallel import torch_threads
from tap_core.plotting import FORMATS, figure_bytes
from tap_core.policies.base import AttributionUnavailable, state_if_read
from tap_core.policies.spec import PolicyRef
from tap_core.sim import CATEGORIES
from tap_core.sim.tasks import SHARED_SCENE, TASKS, task_class

COLUMNS = {"stage1": "Stage 1 (no text)", "stage2": "Stage 2 (instruction)",
           "bc": "Standard BC (instruction)"}
SPEC_STAGE = "policy spec"  # a CheckpointEntry the user named by KIND:PATH (its rel)
VLA_STAGE = "qwen_fast VLA"  # a Qwen2.5-VL FAST folder found in the workspace
TARGET_CHOICES = [*TARGETS, *(f"dim:{k}" for k in range(7))]

Models = Mapping[str, object]  # column title -> loaded policy
Load = Callable[[Path], Episode]  # how the page reads an episode (its cached reader)
FeatureMaps = tuple[str, Callable[[Episode, int], np.ndarray]]  # (title, a frame's raw map)


# ----------------------------------------------------------------------------- columns
def load_any_policy(path: str):
    """A checkpoint, a Qwen2.5-VL FAST folder or a policy spec, loaded."""
    if PolicyRef.is_spec(path):
        return policies.load_policy(path)
    if Path(path).is_dir():
        return policies.load_policy(f"qwen_fast:{path}")
    return checkpoint.load(path)


def default_title(role: str, entry: CheckpointEntry) -> str:
    """A column's title when none is typed: the role of a native checkpoint, or the name of the
    user's policy (a spec or a model folder takes no role's name)."""
    if entry.stage in (SPEC_STAGE, VLA_STAGE):
        goal = "instruction" if role != "stage1" else "next frame"
        return f"{PolicyRef.parse(entry.rel).target.rstrip('/').rsplit('/', 1)[-1]} ({goal})"
    return COLUMNS[role]


def typed_title(typed: str, role: str, entry: CheckpointEntry) -> str:
    """The title typed in a column's box (`$`, which starts matplotlib's maths in a figure
    title, escaped), else the default one."""
    typed = typed.strip()
    return typed.replace("$", r"\$") if typed else default_title(role, entry)


def entry_ref(entry: CheckpointEntry) -> tuple[str, float]:
    """(what `load_any_policy` takes, its version stamp) of a picked entry."""
    if entry.stage == SPEC_STAGE:
        return entry.rel, PolicyRef.parse(entry.rel).stamp()
    return str(entry.path), entry.path.stat().st_mtime


def reads_instruction(role: str) -> bool:
    """Whether a column's model reads an instruction (Stage 1 reads the next frame)."""
    return ROLES[role].goal != "next_obs"


def checkpoint_entries(root: Path) -> tuple[list[CheckpointEntry],
                                            dict[str, CheckpointEntry | None]]:
    """The workspace's checkpoints and Qwen FAST folders, and the fixtures' default per role;
    ([], {}) when the workspace has no checkpoint."""
    found = find_checkpoints(root)
    if not found:
        return [], {}
    defaults = default_checkpoints(root, found)
    found += [CheckpointEntry(Path(root) / rel, rel, VLA_STAGE)
              for rel, spec in policies.discover(root) if spec.startswith("qwen_fast:")]
    return found, defaults


def own_entry(spec: str, root: Path) -> CheckpointEntry:
    """The entry of a policy typed by spec: no code without the opt-in, no path outside."""
    return CheckpointEntry(Path(spec), str(PolicyRef.untrusted(spec, [root])), SPEC_STAGE)


def missing_defaults(defaults: Mapping[str, CheckpointEntry | None]) -> list[str]:
    """The titles of the Stage 1 / Stage 2 columns the fixtures have no checkpoint for."""
    return [COLUMNS[r] for r in ("stage1", "stage2") if defaults.get(r) is None]


def signature(chosen: Mapping[str, CheckpointEntry], cfg: AttentionConfig, *extra) -> str:
    """What a stored result was computed from: shown again only while it still matches."""
    return repr((sorted((r, *entry_ref(e)) for r, e in chosen.items()), vars(cfg), extra))


# ----------------------------------------------------------------------------- episodes
def source_episodes(root: Path) -> list[Path]:
    """The workspace's episodes, instructed (expert) ones first: all three columns can be
    computed on them."""
    eps = list_episodes(root) if root.exists() else []
    return sorted(eps, key=lambda p: not read_meta(p).get("instruction"))


def episode_stamp(path: Path) -> float:
    """When an episode folder was last written (its meta.json's time): a cache key."""
    return (Path(path) / "meta.json").stat().st_mtime


def measurable_episodes(root: Path, roles: Iterable[str], load: Load = read_episode
                        ) -> list[Path]:
    """The workspace's episodes with segmentation that every model of `roles` can be
    attributed on: with an instruction when a Stage 2 / BC column is among them."""
    texts = any(reads_instruction(r) for r in roles)
    return [p for p in (list_episodes(root) if root.exists() else [])
            if load(p).seg is not None and (not texts or read_meta(p).get("instruction"))]


def opening_frame(ep: Episode) -> int:
    """The frame the page opens an episode on: where the gripper approaches the target
    (frame 0 of a demo shows nothing yet), at most the second-last; 0 without segmentation."""
    start = approach_frame(ep.seg) if ep.seg is not None else None
    return min(start or 0, max(0, ep.num_steps - 2))


def episode_name(source: tuple) -> str:
    """What an export calls the episode of a source key ('episode', path, ...) or ('live',
    task, scenario, ...)."""
    return source[2] if source[0] == "live" else str(source[1]).rsplit("/", 1)[-1]


# ----------------------------------------------------------------------------- maps
def frame_map(policy, ep: Episode, frame: int, instruction: str, role: str,
              cfg: AttentionConfig) -> np.ndarray:
    """One raw map (H, W) of one model on one frame."""
    with torch_threads(1):
        return attend(policy, ep, [frame], instruction=instruction, kind=ROLES[role].goal,
                      config=cfg)[0]


def episode_scale(policy, ep: Episode, instruction: str, role: str,
                  cfg: AttentionConfig) -> float:
    """The 99th percentile of one model's maps over every frame of the episode: that model's
    'shared' colour scale."""
    with torch_threads(1):
        maps = attend(policy, ep, range(ep.num_steps), instruction=instruction,
                      kind=ROLES[role].goal, config=cfg)
    return percentile_scale(maps)


def mass_table(maps: Mapping[str, np.ndarray], seg: np.ndarray) -> pd.DataFrame:
    """One frame's region masses per model (columns) beside each region's pixel share."""
    table = {title: frame_masses(m, seg) for title, m in maps.items()}
    table["chance (pixel share)"] = chance_levels(seg)
    return pd.DataFrame(table)


def peaks_text(maps: Mapping[str, np.ndarray], seg: np.ndarray) -> str:
    """Where each model's map peaks, e.g. 'Peak on: Stage 1: gripper; Stage 2: target'."""
    peaks = {title: ", ".join(CATEGORIES[i] for i in sorted(p))
             for title, m in maps.items() for p in peak_categories(m, seg)}
    return "Peak on: " + "; ".join(f"{k}: {v}" for k, v in peaks.items())


def swap_maps(pair: Sequence[np.ndarray], norm: str) -> list[np.ndarray]:
    """The two maps of an instruction swap, scaled: per map, or (per model) both by the
    pair's one 99th percentile, so that they compare on one colour scale."""
    if norm == "per_map":
        return normalise_maps(pair, norm)
    return normalise_maps(pair, "shared", [percentile_scale(pair)] * 2)


def swap_shift(pair: Sequence[np.ndarray]) -> float:
    """How far attention moved between the two instructions (total variation)."""
    return map_shift(*pair)


def instructed_object(instruction: str) -> str | None:
    """The object an instruction names (the source of the task it phrases), None for a text no
    task has."""
    text = instruction.strip().lower()
    return next((cls.source for cls in (*TASKS.values(), *SHARED_SCENE.values())
                 if text in (t.lower() for t in cls.instructions)), None)


def masses_text(scaled: np.ndarray, seg: np.ndarray | None, instruction: str = "",
                task: str = "") -> str:
    """' · pumpkin (the target) 0.41 · gripper 0.12' of a map under `instruction` on an episode
    of `task`: the mass on the object the instruction names. The segmentation tells apart only
    the episode's own target, so another task's object is named with the region it is in;
    '' without segmentation."""
    if seg is None:
        return ""
    masses = frame_masses(scaled, seg)
    gripper = f" · gripper {masses['gripper']:.2f}"
    known = task in TASKS or task in SHARED_SCENE
    roles = task_class(task)(np.random.default_rng(0)).roles() if known else {}
    named = instructed_object(instruction)
    if named is None or not roles:
        return f" · target {masses['target']:.2f}{gripper}"
    if roles.get(named) == "target":
        return f" · {named} (the target) {masses['target']:.2f}{gripper}"
    if named in roles:
        with_it = ", ".join(o for o, r in roles.items() if r == "other" and o != named)
        return (f" · {named}: in 'other' with {with_it}, {masses['other']:.2f} together (this "
                f"episode's segmentation tells apart only its target){gripper}")
    return f" · {named}: not in this scene{gripper}"


# ----------------------------------------------------------------------------- over episodes
def story_masses(models: Models, kinds: Mapping[str, str],
                 episodes: Iterable[tuple[str, Episode]]) -> pd.DataFrame:
    """Region masses with bootstrap 95% intervals of each model over every frame of the
    episodes, with the default attention settings."""
    with torch_threads(1):
        records, segs = measure_episodes(dict(models), episodes, config=AttentionConfig(),
                                         kinds=dict(kinds))
    return summarize_masses(records, segs)


def claim_text(summary: pd.DataFrame) -> str:
    """'Share ÷ chance: gripper Stage 1 ×1.0 [0.9, 1.1], Stage 2 ×2.0 [1.5, 2.5]; target ...'
    of a mass summary, with each interval divided by the same chance."""
    parts = []
    for region in CLAIM_REGIONS:
        rows = summary[(summary.category == region) & (summary.chance > 0)]
        parts.append(f"{region} " + ", ".join(
            f"{r.model} ×{r.share / r.chance:.1f} [{r.lo / r.chance:.1f}, {r.hi / r.chance:.1f}]"
            for r in rows.itertuples()))
    return "Share ÷ chance: " + "; ".join(parts)


FIRM_EPISODES = 5  # below it, the claim's intervals resample too few episodes to lean on


def few_episodes_note(n: int) -> str:
    """What the claim's caption says when its intervals rest on fewer than FIRM_EPISODES."""
    if n >= FIRM_EPISODES:
        return ""
    return (f" Over {n} episode{'' if n == 1 else 's'} the intervals resample only those: add "
            "instructed demos with segmentation to the workspace for a firmer measure.")


def probe_results(natives: Models, named: Sequence[tuple[str, Episode]],
                  progress: Callable[[float, str], None]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(probe table, CKA table) of the native models on the episodes; `progress(fraction,
    text)` as they go."""
    with torch_threads(1):
        feats = probes.model_features(dict(natives), named, progress=lambda i, k: progress(
            0.5 * i / k, f"features: {i}/{k} models"))
        progress(0.5, "ridge probes (episode-grouped) ...")
        return probes.probe_table(feats, named, n_boot=200), probes.cka_table(feats, named)


def stage1_row(title: str, entry: CheckpointEntry) -> dict | None:
    """A native Stage 1's held-out inverse dynamics and stopping rule as its sidecar states
    them; None for any other model."""
    if entry.stage in (SPEC_STAGE, VLA_STAGE):
        return None
    meta = checkpoint.read_sidecar(entry.path)
    if meta.get("stage") != "inverse_dynamics":
        return None
    return {"model": title, **stage1_quality(meta)}


def stage1_table(rows: Sequence[dict]) -> tuple[pd.DataFrame, bool]:
    """The Stage 1 rows as a table ('not measured' where a sidecar has none), and whether any
    is unmeasured."""
    table = pd.DataFrame(rows).replace({ID_COLUMN: {"": "not measured"}})
    return table, any(row[ID_COLUMN] == "" for row in rows)


def sanity_checks(policy, role: str, ep: Episode, frames: Sequence[int], instruction: str,
                  cfg: AttentionConfig) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(parameter randomisation table, deletion curve) of one model on the frames. A policy
    whose weights are elsewhere (served, a plain callable) gets the deletion curve through
    `predict` alone, and a table that says why its weights cannot be randomised here."""
    obs, nxt = frame_inputs(ep, list(frames))
    goal = {"next_obs": nxt} if ROLES[role].goal == "next_obs" else {"instruction": instruction}
    state = state_if_read(policy, np.asarray(ep.states)[list(frames)])
    cams = gradcam(policy, obs, config=cfg, state=state, **goal)
    try:
        cascade(policy)
    except AttributionUnavailable as err:
        frames_rgb = np.stack([np.asarray(ep.frames[f]) for f in frames])
        black_goal = {"instruction": [instruction] * len(frames_rgb)} if "instruction" in goal \
            else {"next_obs": np.stack([np.asarray(ep.frames[f + 1]) for f in frames])}
        return (pd.DataFrame([{"randomised": "not measurable", "why": str(err)}]),
                occlusion.deletion_curve(policy, frames_rgb, cams, state=state, **black_goal))
    return (parameter_randomisation(policy, obs, config=cfg, **goal),
            deletion_curve(policy, obs, cams, **goal))


# ----------------------------------------------------------------------------- export
def grid_files(models: Models, kinds: Mapping[str, str], name: str, ep: Episode,
               frames: Sequence[int], others: Sequence[tuple[str, Episode]], frame: int, *,
               config: AttentionConfig, instruction: str, normalisation: str,
               feature: FeatureMaps | None = None) -> dict[str, bytes]:
    """The publication grid in every format (PNG 300 dpi, PDF, SVG): rows for `frames` of the
    episode, then one per other (label, episode), at `frame` where it has one (its last
    otherwise); with `feature`, a last column of a dictionary feature's map on each row's frame,
    scaled like the Grad-CAM columns; each file's metadata names the episode, the frames and
    the instruction."""
    rows = grid_rows(dict(models), [(name, ep)], list(frames), config=config,
                     instruction=instruction, kinds=dict(kinds))
    where = [(ep, f) for f in frames]
    for label, other in others:
        at = min(frame, other.num_steps - 1)
        rows += grid_rows(dict(models), [(label, other)], [at], config=config,
                          instruction=instruction, kinds=dict(kinds))
        where.append((other, at))
    columns = list(models)
    if feature is not None:
        title, raw = feature
        for row, (episode, t) in zip(rows, where, strict=True):
            row.maps.append(np.asarray(raw(episode, t), dtype=np.float32))
        columns.append(title)
    fig = attention_grid(rows, columns, normalisation, config=config,
                         instruction=instruction)
    said = (f"TAP Workbench attention grid: episode {name}, frames "
            f"{','.join(map(str, frames))}, instruction {instruction!r}"
            + (f", feature {feature[0]}" if feature is not None else ""))
    return {fmt: figure_bytes(fig, fmt, description=said) for fmt in FORMATS}
