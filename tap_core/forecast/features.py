"""Per-step features of stored rollouts, for the failure detectors. What a step's vector holds
depends on what the episode's policy lets us read (`feature_source`):

- a native (white-box) checkpoint: each step's stored physics state restored and rendered by
  the replay (`tap_core.evaluation.replay.simulate`), the policy forwarded on those frames as
  `tap_core.attention.probes.features` does (phi's pooled map, the keypoint tokens' (x, y) per
  channel, f_theta's readout), and the action the env got (PARTS);
- a `qwen_fast:` policy: the same frames through the VLM, its last hidden state mean-pooled
  over the prompt (image and instruction tokens), and the action (HIDDEN_PARTS);
- a black box (`remote:` server, `callable:` code, a registered kind): no internals to read,
  so the action and its statistics over the last `ACTION_WINDOW` steps, from the stored trace
  alone (ACTION_PARTS), said so in the notes.

Optionally, for the action-consistency detector (`detectors.ActionConsistency`, STAC-like),
the spread of the policy's actions under small observation noise (`action_spread`): K noisy
copies of each frame, the policy's action (a chunked policy: its whole chunk) on each, the
per-dimension standard deviation over the copies. It is kept beside the vector, never in it.

Cached per episode as `<cache>/<policy fingerprint>/<uid>.npz` (the spread as
`<uid>.<ConsistencyConfig.tag>.npz`), so a second run reads them instead of rendering again."""

from __future__ import annotations

import json
import os
import re
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from tap_core import checkpoint
from tap_core.attention.probes import FEATURES
from tap_core.attention.probes import features as policy_features
from tap_core.data.episode import Episode
from tap_core.errors import AnalysisError, TapError
from tap_core.evaluation.protocol import EXPERT, fingerprint
from tap_core.evaluation.replay import POLICY_CAMERA, ReplayConfig, replay_source, simulate
from tap_core.features.hidden import frames_hidden
from tap_core.features.readers import SERVED, ServedReader
from tap_core.policies.base import load_ref
from tap_core.policies.native import NativePolicy
from tap_core.policies.remote import FEATURES_KEY
from tap_core.policies.spec import NATIVE, PolicyRef

PARTS = (*FEATURES, "action")  # a native policy's step vector, in order
HIDDEN_PARTS = ("hidden", "action")  # a qwen_fast policy's: pooled last hidden state, action
SERVED_PARTS = (SERVED, "action")  # a server's that offers them: its reply's features, action
ACTION_PARTS = ("action", "action_stats")  # a black box's: what it did, nothing inside
ORDER = (*FEATURES, "hidden", SERVED, "action", "action_stats")  # how parts are concatenated
CONSISTENCY = "consistency"  # the action spread under observation noise: beside x, not in it
KIND_PARTS = {"native": PARTS, "hidden": HIDDEN_PARTS, "served": SERVED_PARTS,
              "actions": ACTION_PARTS}
QWEN_KIND = "qwen_fast"
ACTION_WINDOW = 5  # steps (1 s at 5 Hz) over which a black box's action statistics run
CACHE_VERSION = 1  # bumped when what an entry holds changes
REPLAY = ReplayConfig(size=128, cameras=(POLICY_CAMERA,), segmentation=False, agreement=False)


@dataclass
class EpisodeFeatures:
    """One stored rollout's per-step features (T, F) with what the detectors split by."""

    uid: str
    episode_id: int
    model: str  # the arm (results-store model name)
    task: str
    scenario: str
    success: bool
    parts: dict[str, np.ndarray]  # part name -> (T, k) arrays (KIND_PARTS, CONSISTENCY)

    @property
    def x(self) -> np.ndarray:
        """The step features (T, F): the parts present side by side, in ORDER (the
        consistency part stays out: only its own detector reads it)."""
        return np.concatenate([self.parts[p] for p in ORDER if p in self.parts],
                              axis=1).astype(np.float32)

    @property
    def num_steps(self) -> int:
        return int(len(self.parts["action"]))

    @property
    def part_names(self) -> list[str]:
        return [p for p in ORDER if p in self.parts]


@dataclass(frozen=True)
class FeatureSource:
    """What an episode's features can be read from: `kind` is "native" (the checkpoint's
    modules), "hidden" (a qwen_fast VLM's last hidden state), "served" (a `remote:` server,
    whose replies may carry features: `served_source` settles it) or "actions" (a black box:
    the stored actions only); `policy` the resolved path or spec; `fingerprint` names the
    cache folder."""

    kind: str
    policy: str
    fingerprint: str
    note: str = ""


@dataclass(frozen=True)
class ConsistencyConfig:
    """K noisy copies of each frame: Gaussian pixel noise of `pixel_sigma` (uint8 levels) and
    a shift of up to `shift` pixels each way (edges repeated), drawn from `seed` and the
    episode's uid."""

    k: int = 4  # copies per frame (the spread of 4 draws; 36,000 fixture steps x 4 forwards)
    pixel_sigma: float = 4.0
    shift: int = 2
    seed: int = 0
    batch: int = 64  # frames per policy call

    @property
    def tag(self) -> str:
        return f"consistency-k{self.k}-s{self.pixel_sigma:g}-p{self.shift}-r{self.seed}"


def native_checkpoint(episode: dict[str, Any], roots: Sequence[Path]) -> Path | None:
    """The native (white-box) checkpoint an episode was run with, found inside `roots`, or
    None for the expert, a policy spec (`qwen_fast:`, a server) or a missing file."""
    ckpt = episode.get("checkpoint") or ""
    if not ckpt or ckpt == EXPERT:
        return None
    try:
        ref = PolicyRef.parse(ckpt)
        if ref.is_expert or ref.kind != NATIVE:
            return None
        return ref.resolve(roots).native_file
    except Exception:  # noqa: BLE001 (a missing or refused path: not a white-box episode here)
        return None


def feature_source(episode: dict[str, Any], roots: Sequence[Path]) -> FeatureSource | None:
    """Where an episode's features come from, or None (the expert, no checkpoint, a native
    checkpoint or a qwen_fast folder missing from `roots`)."""
    ckpt = episode.get("checkpoint") or ""
    if not ckpt or ckpt == EXPERT:
        return None
    path = native_checkpoint(episode, roots)
    if path is not None:
        return FeatureSource("native", str(path), fingerprint(str(path)))
    try:
        ref = PolicyRef.parse(ckpt)
    except TapError:
        return None
    if ref.is_expert or ref.kind == NATIVE:
        return None  # a native checkpoint that is not here
    if ref.kind == QWEN_KIND:
        try:
            ref = ref.resolve(roots)
            return FeatureSource("hidden", str(ref), ref.fingerprint())
        except (TapError, OSError):
            return None
    spec = str(ref)
    if ref.is_remote:
        return FeatureSource("served", spec, "served-" + _digest(spec))
    return _actions_only(spec, f"{spec} is a black box ({ref.kind}:)")


def _actions_only(spec: str, why: str) -> FeatureSource:
    return FeatureSource("actions", spec, "actions-" + _digest(spec),
                         f"{why}: its episodes get the action-only features (the action and "
                         f"its statistics over {ACTION_WINDOW} steps), no internals")


def served_source(source: FeatureSource, policies: dict[str, Any]) -> FeatureSource:
    """A served policy's source once its server has been asked: "served" where its metadata
    offers features (the policy kept in `policies`; the cache keyed by the spec and what the
    server says it serves), else "actions", with the reason (no features, not reachable)."""
    try:
        policy = _load_policy(source)
    except TapError as err:
        return _actions_only(source.policy, f"{source.policy} did not answer ({err})")
    offered = policy.metadata.get(FEATURES_KEY)
    if not isinstance(offered, dict):
        policy.close()
        return _actions_only(source.policy, f"{source.policy} offers no features")
    policies[source.policy] = policy
    served = json.dumps({k: policy.metadata.get(k) for k in ("policy", FEATURES_KEY)},
                        sort_keys=True, default=str)
    return FeatureSource("served", source.policy,
                         f"served-{_digest(source.policy)}-{_digest(served)}",
                         f"{source.policy} serves {policy.name!r}'s {offered.get('layer')!r} "
                         "features: its episodes' step vector is those and the action")


def served_features(policy: Any, episode: Episode) -> np.ndarray:
    """A served policy's reply `features` on frames 0 .. T-1 (T, width), asked as its
    dictionaries ask it (features.readers.ServedReader: the instruction, or the next frame)."""
    reader, steps = ServedReader(policy), len(episode.frames) - 1
    return np.concatenate([reader.capture(episode, s, min(s + reader.batch, steps))[0][SERVED]
                           .numpy() for s in range(0, steps, reader.batch)]).astype(np.float32)


def _digest(text: str) -> str:
    return f"{zlib.crc32(text.encode()):08x}"


# ----------------------------------------------------------------------------- features
def render(episode: dict[str, Any], roots: Sequence[Path]) -> Episode:
    """A stored episode's states restored and rendered at the policy camera: the frames the
    policy saw (sensor noise included), with its actions and instruction."""
    src = replay_source(episode, roots)
    if src.trace.states is None:
        raise AnalysisError(f"episode {episode.get('id')}: its trace has no physics states "
                            "(tap traces adds them)")
    replay = simulate(src, REPLAY)
    return Episode(frames=replay.observations, actions=replay.actions, states=replay.states,
                   instruction=src.trace.instruction or episode.get("instruction") or "",
                   task=src.task, source="rollout", seed=src.seed)


def compute(policy: Any, episode: dict[str, Any], roots: Sequence[Path], *,
            kind: str = "native", consistency: ConsistencyConfig | None = None,
            features: bool = True) -> dict[str, np.ndarray]:
    """The features of one stored episode: its frames restored and rendered (`render`), then
    the policy's features on frames 0 .. T-1 and the T stored actions; with `consistency`,
    also the action spread under observation noise (CONSISTENCY); `features=False` computes
    the spread alone."""
    ep = render(episode, roots)
    out: dict[str, np.ndarray] = {}
    if features:
        if kind == "hidden":
            out["hidden"] = hidden_features(policy, ep)
        elif kind == "served":
            out[SERVED] = served_features(policy, ep)
        else:
            out |= {k: v.astype(np.float32) for k, v in policy_features(policy, ep).items()}
        out["action"] = np.asarray(ep.actions, np.float32)
    if consistency is not None:
        agent = policy
        if kind == "native":
            agent = NativePolicy(policy)
        out[CONSISTENCY] = action_spread(agent, ep, consistency, str(episode.get("uid") or ""))
    return out


def hidden_features(policy: Any, episode: Episode, batch: int = 8) -> np.ndarray:
    """A qwen_fast policy's last hidden state on frames 0 .. T-1 with the episode's
    instruction (the next frame for a policy that reads one), mean-pooled over the prompt's
    tokens (T, hidden): one forward per frame, no generation. The dictionaries' `hidden`
    layer (tap_core.features.hidden, its owner) reads the same rows."""
    return frames_hidden(policy, episode.frames, episode.instruction, batch)


def action_features(actions: np.ndarray, window: int = ACTION_WINDOW) -> dict[str, np.ndarray]:
    """A black box's step features from its actions alone: the action (T, 7) and, causally,
    its change from the step before and its spread over the last `window` steps (T, 14)."""
    a = np.asarray(actions, np.float32)
    delta = np.diff(a, axis=0, prepend=a[:1])
    spread = np.stack([a[max(0, t - window + 1) : t + 1].std(0) for t in range(len(a))])
    return {"action": a, "action_stats": np.concatenate([delta, spread], 1).astype(np.float32)}


# ----------------------------------------------------------------------------- consistency
def noisy_copies(frame: np.ndarray, cfg: ConsistencyConfig, rng: np.random.Generator
                 ) -> np.ndarray:
    """K copies (K, H, W, 3) uint8 of one frame, each shifted by up to `shift` pixels (edges
    repeated) and given Gaussian pixel noise of `pixel_sigma` levels."""
    h, w = frame.shape[:2]
    p = cfg.shift
    padded = np.pad(frame, ((p, p), (p, p), (0, 0)), mode="edge") if p else frame
    out = np.empty((cfg.k, h, w, 3), np.uint8)
    for i in range(cfg.k):
        dy, dx = rng.integers(-p, p + 1, 2) if p else (0, 0)
        crop = padded[p + dy : p + dy + h, p + dx : p + dx + w].astype(np.float32)
        crop += rng.normal(0.0, cfg.pixel_sigma, crop.shape)
        out[i] = np.clip(np.rint(crop), 0, 255).astype(np.uint8)
    return out


def action_spread(policy: Any, episode: Episode, cfg: ConsistencyConfig,
                  uid: str = "") -> np.ndarray:
    """Per step, the standard deviation over K noisy copies of frame t of the policy's action
    (T, 7), in the env's units; for a policy that predicts chunks (`predict_chunk`), of its
    whole chunk, averaged over the chunk's steps. The noise is drawn from `cfg.seed` and
    `uid`: the same episode gets the same copies."""
    frames = np.asarray(episode.frames)
    steps = len(frames) - 1
    rng = np.random.default_rng([cfg.seed, zlib.crc32(uid.encode())])
    copies = np.concatenate([noisy_copies(frames[t], cfg, rng) for t in range(steps)])
    goal_next = "instruction" not in policy.conditioning or not (episode.instruction or "")
    predict = getattr(policy, "predict_chunk", None) or policy.predict
    acts = []
    for s in range(0, len(copies), cfg.batch):
        rgb = copies[s : s + cfg.batch]
        if goal_next:  # a Stage 1 policy: the clean next frame is its goal
            nxt = frames[1:][np.arange(s, s + len(rgb)) // cfg.k]
            acts.append(np.asarray(predict(rgb, next_obs=nxt), np.float64))
        else:
            acts.append(np.asarray(predict(rgb, instruction=[episode.instruction] * len(rgb)),
                                   np.float64))
    a = np.concatenate(acts)
    a = a.reshape(steps, cfg.k, -1, a.shape[-1])  # (T, K, chunk, 7); chunk 1 for predict
    return a.std(axis=1).mean(axis=1).astype(np.float32)


# ----------------------------------------------------------------------------- cache
class FeatureCache:
    """Features on disk, one npz per (policy fingerprint, episode uid[, tag])."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    def path(self, fp: str, uid: str, tag: str = "") -> Path:
        """`<root>/<fingerprint>/<uid>[.<tag>].npz`, each name kept to safe characters."""
        return self.root / _safe(fp) / f"{_safe(uid)}{'.' + _safe(tag) if tag else ''}.npz"

    def load(self, fp: str, uid: str, steps: int | None = None,
             parts: Sequence[str] = PARTS, tag: str = "") -> dict[str, np.ndarray] | None:
        """The cached `parts`, or None when absent, unreadable, of another version or of
        another length than `steps`."""
        path = self.path(fp, uid, tag)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                if int(data["version"]) != CACHE_VERSION:
                    return None
                found = {p: data[p] for p in parts}
        except (OSError, ValueError, KeyError):
            return None
        if steps is not None and any(len(v) != steps for v in found.values()):
            return None
        return found

    def save(self, fp: str, uid: str, parts: dict[str, np.ndarray], tag: str = "") -> Path:
        path = self.path(fp, uid, tag)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, version=np.array(CACHE_VERSION), **parts)
        os.replace(tmp, path)
        return path


def _safe(name: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).lstrip(".")
    if not safe:
        raise AnalysisError(f"{name!r} names no feature cache entry")
    return safe


def _load_policy(source: FeatureSource):
    if source.kind == "native":
        return checkpoint.load(Path(source.policy)).eval()
    ref = PolicyRef.parse(source.policy)
    ref.check_trusted()
    return load_ref(ref)


def _episode_parts(row: dict[str, Any], roots: Sequence[Path], source: FeatureSource,
                   cache: FeatureCache, policies: dict[str, Any],
                   consistency: ConsistencyConfig | None) -> dict[str, np.ndarray]:
    """One episode's parts from the cache, else computed (and cached)."""
    uid, steps = str(row["uid"]), row.get("steps")
    want = KIND_PARTS[source.kind]
    parts = cache.load(source.fingerprint, uid, steps, want)
    if parts is None and source.kind == "actions":
        trace = replay_source(row, roots).trace
        if trace.actions is None:
            raise AnalysisError(f"episode {row.get('id')}: its trace stores no actions")
        parts = action_features(trace.actions)
        cache.save(source.fingerprint, uid, parts)
    spread = None
    if consistency is not None and source.kind != "actions":
        got = cache.load(source.fingerprint, uid, steps, (CONSISTENCY,), consistency.tag)
        spread = None if got is None else got[CONSISTENCY]
    need_spread = consistency is not None and source.kind != "actions" and spread is None
    if parts is None or need_spread:
        if source.policy not in policies:
            policies[source.policy] = _load_policy(source)
        new = compute(policies[source.policy], row, roots, kind=source.kind,
                      consistency=consistency if need_spread else None,
                      features=parts is None)
        if parts is None:
            parts = {p: new[p] for p in want}
            cache.save(source.fingerprint, uid, parts)
        if need_spread:
            spread = new[CONSISTENCY]
            cache.save(source.fingerprint, uid, {CONSISTENCY: spread}, consistency.tag)
    return parts if spread is None else {**parts, CONSISTENCY: spread}


def store_features(rows: Sequence[dict[str, Any]], roots: Sequence[Path],
                   cache: FeatureCache, *, progress: bool = True,
                   consistency: ConsistencyConfig | None = None,
                   notes: list[str] | None = None,
                   on_episode: Callable[[int, int], None] | None = None
                   ) -> tuple[list[EpisodeFeatures], list[str]]:
    """The features of every stored episode in `rows` run by a policy (`feature_source`),
    read from the cache or computed (and cached); with `consistency`, each white-box,
    qwen_fast or feature-serving episode's action spread too (a black box's is not computed:
    it is not queried again). A `remote:` server is asked once whether it serves features
    (`served_source`). Returns them and one line per episode skipped (the expert, a policy
    not here, an unfinished outcome, no states), never dropped silently; `notes` gets one
    line per served policy and per black box read from its actions alone."""
    policies: dict[str, Any] = {}
    settled: dict[str, FeatureSource] = {}  # served specs, once their servers were asked
    out, skipped, said = [], [], set()
    bar = tqdm(total=len(rows), desc="forecast features", unit="episode", disable=not progress)
    for n, row in enumerate(rows):
        bar.update()
        if on_episode:
            on_episode(n + 1, len(rows))
        source = feature_source(row, roots)
        if source is not None and source.kind == "served":
            if source.policy not in settled:
                settled[source.policy] = served_source(source, policies)
            source = settled[source.policy]
        if source is None or row.get("success") is None or row.get("source", "sim") != "sim":
            skipped.append(f"episode {row.get('id')}: {row.get('model') or '?'} is no policy "
                           "run with an outcome here (expert, import or a missing checkpoint)")
            continue
        if source.note and source.policy not in said:
            said.add(source.policy)
            if notes is not None:
                notes.append(source.note)
        try:
            parts = _episode_parts(row, roots, source, cache, policies, consistency)
        except (AnalysisError, TapError) as err:
            skipped.append(f"episode {row.get('id')}: {err}")
            continue
        out.append(EpisodeFeatures(str(row["uid"]), int(row["id"]), str(row.get("model") or ""),
                                   str(row.get("task") or ""), str(row.get("scenario") or ""),
                                   bool(row["success"]), parts))
    bar.close()
    return out, skipped


def fingerprint_of(rows: Sequence[dict[str, Any]], roots: Sequence[Path]) -> dict[str, str]:
    """Per arm (model name), the fingerprint of the policy its episodes' features came from."""
    out = {}
    for row in rows:
        source = feature_source(row, roots)
        if source is not None and row.get("model") not in out:
            out[str(row.get("model"))] = source.fingerprint
    return out
