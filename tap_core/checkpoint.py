"""Checkpoints: safetensors weights + a JSON sidecar (config, stage, action
normalisation statistics, vocabulary, data and training provenance).

`save(policy, "runs/x/final")` writes `final.safetensors` and `final.json`;
`load` accepts either file or the common stem. Never unpickles."""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from tap_core.errors import CheckpointError, ConfigError
from tap_core.jsontypes import is_int
from tap_core.model import Stage, TapConfig, TapPolicy, Vocabulary
from tap_core.workspace import file_sha256

FORMAT = "tap-checkpoint"
VERSION = 1
PICKLE_SUFFIXES = (".pt", ".pth", ".ckpt", ".pkl", ".pickle", ".bin")


def paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """(weights, sidecar) paths for a checkpoint given by either file or its stem."""
    path = Path(path)
    if path.suffix in (".safetensors", ".json"):
        path = path.with_suffix("")
    return path.with_name(path.name + ".safetensors"), path.with_name(path.name + ".json")


def save(policy: TapPolicy, path: str | os.PathLike, provenance: dict | None = None) -> Path:
    """Write the policy atomically (temporary files, then rename); returns the weights path."""
    weights, sidecar = paths(path)
    weights.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    tmp_w = weights.with_name(f".{weights.name}.tmp")
    tmp_j = sidecar.with_name(f".{sidecar.name}.tmp")
    save_file(state, str(tmp_w))
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "stage": policy.stage,
        "config": dataclasses.asdict(policy.cfg),
        "vocab": policy.vocab.words,
        "action_low": policy.action_low.tolist(),
        "action_high": policy.action_high.tolist(),
        "weights_sha256": file_sha256(tmp_w),
        "provenance": provenance or getattr(policy, "provenance", {}),
    }
    tmp_j.write_text(json.dumps(meta, indent=1))
    os.replace(tmp_w, weights)
    os.replace(tmp_j, sidecar)
    return weights


def read_sidecar(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint's JSON metadata, validated."""
    weights, sidecar = paths(path)
    given = Path(path)
    if given.suffix in PICKLE_SUFFIXES or _looks_pickled(given):
        raise CheckpointError(
            f"{given} looks like a pickle / torch.save file; checkpoints load only through "
            "safetensors (never unpickled). Re-save it with tap_core.checkpoint.save."
        )
    if not weights.is_file():
        raise CheckpointError(f"no checkpoint at {weights} (expected a .safetensors file)")
    if not sidecar.is_file():
        raise CheckpointError(f"checkpoint {weights} has no JSON sidecar {sidecar.name}")
    try:
        meta = json.loads(sidecar.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as err:
        raise CheckpointError(f"{sidecar} is not valid JSON (truncated?): {err}") from err
    except OSError as err:
        raise CheckpointError(f"{sidecar} cannot be read: {err}") from err
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise CheckpointError(f"{sidecar} is not a TAP checkpoint (format {found!r:.40})")
    version = meta.get("version", 0)
    if not is_int(version):
        raise CheckpointError(f"{sidecar}: version {version!r:.40} is not a whole number")
    if version > VERSION:
        raise CheckpointError(f"{sidecar} has format version {meta['version']}; this code "
                              f"reads up to {VERSION}: upgrade tap-workbench")
    _check_types(meta, sidecar)
    return meta


def _check_types(meta: dict[str, Any], sidecar: Path) -> None:
    """The sidecar fields `load` reads, with the types it needs (sizes: TapConfig's bounds)."""
    vocab = meta.get("vocab", [])
    if not isinstance(vocab, list) or not all(isinstance(w, str) for w in vocab) or \
            len(vocab) > 1_000_000:
        raise CheckpointError(f"{sidecar}: vocab must be a list of words")
    for key, kind in (("config", dict), ("provenance", dict), ("stage", str)):
        if key in meta and not isinstance(meta[key], kind):
            raise CheckpointError(f"{sidecar}: {key} must be {'an object' if kind is dict else 'text'}")


def load(path: str | os.PathLike, config: TapConfig | None = None,
         map_location: str = "cpu") -> TapPolicy:
    """Load a policy. With `config`, refuse a checkpoint whose config differs."""
    meta = read_sidecar(path)
    weights, _ = paths(path)
    if not isinstance(meta.get("config"), dict):
        raise CheckpointError(f"{weights}: the sidecar's config must be an object")
    config_fields = dict(meta["config"])
    config_fields.setdefault("film", False)  # saved before FiLM existed: a model without it
    try:
        cfg = TapConfig(**config_fields)
    except (TypeError, ConfigError) as err:
        raise CheckpointError(f"{weights}: config in the sidecar is not a TapConfig: {err}") from err
    if config is not None and config != cfg:
        diff = {k: (v, getattr(config, k)) for k, v in dataclasses.asdict(cfg).items()
                if getattr(config, k) != (tuple(v) if isinstance(v, list) else v)}
        raise CheckpointError(f"{weights} was saved with another config; differing fields "
                              f"(checkpoint, requested): {diff}")
    if meta.get("weights_sha256") and meta["weights_sha256"] != file_sha256(weights):
        raise CheckpointError(f"{weights} does not match its sidecar's checksum: the file is "
                              "truncated or was replaced")
    try:
        state = load_file(str(weights), device=map_location)
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{weights} is not a readable safetensors file: {err}") from err
    policy = TapPolicy(cfg, Vocabulary(meta.get("vocab", [])[2:]))
    expected = policy.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(k for k in set(expected) & set(state) if expected[k].shape != state[k].shape)
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{weights} does not fit its config: missing {missing[:5]}, unexpected "
            f"{unexpected[:5]}, wrong shapes {wrong[:5]}"
        )
    policy.load_state_dict(state)
    low, high = policy.action_low, policy.action_high
    if not (bool(torch.isfinite(low).all()) and bool(torch.isfinite(high).all())
            and bool((low <= high).all())):
        raise CheckpointError(f"{weights}: its action range is not finite, or low > high; the "
                              "policy's actions could not be de-normalised")
    not_finite = sorted(k for k, v in state.items() if v.is_floating_point()
                        and not bool(torch.isfinite(v).all()))
    if not_finite:
        raise CheckpointError(f"{weights}: weights {not_finite[:3]} hold NaN or infinity; the "
                              "run that saved it diverged")
    try:
        policy.stage = Stage(meta.get("stage", Stage.UNTRAINED))
    except ValueError:
        raise CheckpointError(f"{paths(path)[1]}: unknown stage {meta.get('stage')!r}; allowed: "
                              f"{', '.join(s.value for s in Stage)}") from None
    policy.provenance = meta.get("provenance", {})
    return policy.eval()


# what `save` writes and `load` reads: `update_sidecar` leaves these to `save`
RESERVED = ("format", "version", "stage", "config", "vocab", "action_low", "action_high",
            "weights_sha256", "provenance")


def update_sidecar(path: str | os.PathLike, key: str, value: Any) -> Path:
    """Store `value` (JSON-serialisable) under `key` in a checkpoint's sidecar, atomically
    (a temporary file, then rename); the weights are not touched (policy fingerprints hash
    the weights only, so they do not change). Refuses the keys `save` owns (RESERVED) and a
    sidecar whose checksum no longer matches its weights. Returns the sidecar path."""
    if key in RESERVED:
        raise CheckpointError(f"sidecar key {key!r} is written by checkpoint.save; choose "
                              f"another than {', '.join(RESERVED)}")
    meta = read_sidecar(path)
    weights, sidecar = paths(path)
    if meta.get("weights_sha256") and meta["weights_sha256"] != file_sha256(weights):
        raise CheckpointError(f"{weights} does not match its sidecar's checksum; not "
                              "annotating a sidecar of other weights")
    meta[key] = value
    tmp = sidecar.with_name(f".{sidecar.name}.tmp")
    try:
        tmp.write_text(json.dumps(meta, indent=1, allow_nan=False))
    except (TypeError, ValueError) as err:
        tmp.unlink(missing_ok=True)
        raise CheckpointError(f"sidecar entry {key!r} is not JSON-serialisable: {err}") from err
    os.replace(tmp, sidecar)
    return sidecar


def _looks_pickled(path: Path) -> bool:
    if not path.is_file() or path.suffix == ".json":
        return False
    with open(path, "rb") as f:
        head = f.read(9)
    if head[8:9] == b"{":  # safetensors: a u64 header length, then the JSON header (whose
        return False  # length's first byte may well be 0x80)
    return head[:1] == b"\x80" or head[:2] == b"PK"  # pickle protocol 2+ / torch zip archive


__all__ = ["save", "load", "read_sidecar", "paths", "update_sidecar"]


# ----------------------------------------------------------------------------- workspace
class Role(NamedTuple):
    """One of the three checkpoints the pages compare."""

    stage: Stage  # the sidecar's stage
    word: str  # what the file name contains
    goal: str  # what the policy reads beside o_t: "next_obs" or "instruction"


ROLES = {
    "stage1": Role(Stage.INVERSE_DYNAMICS, "stage1", "next_obs"),
    "stage2": Role(Stage.BEHAVIOR_CLONING, "stage2", "instruction"),
    "bc": Role(Stage.BEHAVIOR_CLONING, "bc", "instruction"),
}


@dataclass
class CheckpointEntry:
    """A checkpoint found in the workspace: its weights path, path relative to the root, stage."""

    path: Path
    rel: str
    stage: str


def find_checkpoints(root: Path) -> list[CheckpointEntry]:
    """Every readable TAP checkpoint (safetensors + sidecar) under `root`, sorted by path."""
    found = []
    for weights in sorted(Path(root).rglob("*.safetensors")):
        if weights.name.startswith("."):
            continue
        try:
            stage = read_sidecar(weights).get("stage", "untrained")
        except CheckpointError:
            continue
        found.append(CheckpointEntry(weights, str(weights.relative_to(root)), stage))
    return found


def default_checkpoints(root: Path, found: Sequence[CheckpointEntry] | None = None
                        ) -> dict[str, CheckpointEntry | None]:
    """The fixtures' Stage 1 / Stage 2 / BC checkpoints in the workspace's `checkpoints/` folder:
    sidecar stage and a name containing 'stage1', 'stage2' or 'bc' ('final' preferred)."""
    found = find_checkpoints(root) if found is None else found
    out: dict[str, CheckpointEntry | None] = {}
    for name, role in ROLES.items():
        hits = [c for c in found if c.rel.startswith("checkpoints") and c.stage == role.stage
                and role.word in c.rel.lower()]
        hits.sort(key=lambda c: ("final" not in c.path.name, len(c.rel), c.rel))
        out[name] = hits[0] if hits else None
    return out
