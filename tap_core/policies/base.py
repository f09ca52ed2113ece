"""The `Policy` interface every page, `tap evaluate`, attention analysis and perturbation run
takes, the registry of policy kinds, and `discover` for a workspace folder.

A policy maps uint8 frames to 7-D actions in the environment's units:

    actions = policy.predict(rgb)                             # rgb (B, H, W, 3) uint8
    actions = policy.predict(rgb, next_obs=rgb_next)          # Stage 1: inverse dynamics
    actions = policy.predict(rgb, instruction=["put ..."])    # Stage 2 / BC

`policy.conditioning` says which goal it reads; `policy.input_size` the (H, W) it works at;
`policy.attribution()` what gradient methods need (see `AttributionSpec`).

Specs name a policy as text, `KIND:PATH[?key=value&key=value]`:

    tap:runs/stage2/final.safetensors        a native TapPolicy checkpoint (file or stem)
    qwen_fast:/models/tap-3b                 a Qwen2.5-VL + FAST folder (the authors' model)
    qwen_fast:/models/tap-3b?fast=/models/fast&unnorm_key=bridge_orig&device=cuda
    callable:my_pkg.policies:load            a Python factory, called with no argument
    callable:my_pkg.policies:load@/weights   ... called with "/weights" as its one argument
    callable:my_pkg.policies:load@/w?size=224x224&conditioning=instruction
    remote:ws://127.0.0.1:8000?execute=4     a policy server (openpi protocol; tap serve)

Options after `?` are passed to the kind's loader as strings (each loader documents its own).
Kinds are registered with `@register_kind("name")`; a package can add one through the
`tap_workbench.policies` entry-point group, each entry point naming a loader
`load(path: str, **options: str) -> Policy`:

    [project.entry-points."tap_workbench.policies"]
    my_vla = "my_pkg.tap_adapter:load"
"""

from __future__ import annotations

import importlib
import inspect
import json
import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from tap_core.checkpoint import read_sidecar
from tap_core.errors import CheckpointError, ConfigError, TapError
from tap_core.policies.spec import SPEC_HELP, PolicyRef

GOALS = ("next_obs", "instruction")
NEXT_OBS = frozenset({"next_obs"})
INSTRUCTION = frozenset({"instruction"})
EITHER = frozenset(GOALS)
ACTION_SPACES = ("normalised", "env")
ENTRY_POINT_GROUP = "tap_workbench.policies"
MAX_FRAME_SIDE = 4096  # pixels: what a size= option may ask for


class PolicyInputError(TapError, ValueError):
    """Frames or goals a policy cannot take (shape, dtype, missing or unexpected goal)."""


# ----------------------------------------------------------------------------- attribution
@dataclass(frozen=True)
class AttributionSpec:
    """What a gradient attribution needs from a policy, whatever its architecture.

    A generic Grad-CAM (`tap_core.policies.attribution.gradcam`) does, in order:
    `x, goal = inputs(rgb, instruction=..., next_obs=...)`; hooks `module`, runs
    `actions = forward(x, goal)` with gradients, keeps `select(module_output)` and its
    gradient, and maps both through `to_grid(t, batch)` to (B, C, h, w) on the frame's grid.

    - `module`: the layer to hook (its forward output is captured once per `forward` call).
    - `inputs(rgb_uint8, *, instruction=None, next_obs=None) -> (x, goal)`: `x` a float
      tensor (B, 3, h, w) in [0, 1] at the policy's working resolution (what input-gradient
      methods perturb), `goal` an opaque object for `forward` (instruction ids, next frames,
      greedy tokens, ...). Raises PolicyInputError on bad input.
    - `forward(x, goal) -> (B, 7)`: differentiable actions, in `action_space` units.
    - `to_env(actions) -> actions` in env units, differentiable (identity if already env).
    - `select(output) -> Tensor`: the tensor inside the module's output (a module may return
      a tuple or a ModelOutput); called inside the hook.
    - `to_grid(t, batch) -> (B, C, h, w)`: a pure re-indexing (slice, reshape, permute) of the
      selected tensor onto the image grid of o_t. Because it is linear it is applied to the
      activation and to its gradient alike. A conv layer: identity (or the o_t half when o_t
      and o_{t+1} went through it as one batch); a token sequence: a reshape by its grid and
      token order.
    - `cascade`: the model's parts, output side first, for the parameter-randomisation check.
    """

    module: nn.Module
    inputs: Callable[..., tuple[torch.Tensor, Any]]
    forward: Callable[[torch.Tensor, Any], torch.Tensor]
    to_grid: Callable[[torch.Tensor, int], torch.Tensor]
    select: Callable[[Any], torch.Tensor] = field(default=lambda out: first_tensor(out))
    to_env: Callable[[torch.Tensor], torch.Tensor] = field(default=lambda a: a)
    action_space: str = "normalised"  # units of forward's actions: see ACTION_SPACES
    layer: str = ""  # a readable name of the hooked layer (figure captions, caches)
    cascade: tuple[tuple[str, nn.Module], ...] = ()
    """(name, module) parts, output side first, that the parameter-randomisation sanity check
    re-initialises one after another (tap_core.attention.sanity); empty: no such check"""

    def __post_init__(self) -> None:
        if self.action_space not in ACTION_SPACES:
            raise ConfigError(f"AttributionSpec.action_space {self.action_space!r} is not one "
                              f"of {', '.join(ACTION_SPACES)}")


def first_tensor(output: Any) -> torch.Tensor:
    """The tensor in a module's output: itself, or the first tensor of a tuple / ModelOutput."""
    if isinstance(output, torch.Tensor):
        return output
    values = output.values() if hasattr(output, "values") else output
    for v in values:
        if isinstance(v, torch.Tensor):
            return v
    raise TapError(f"module output of type {type(output).__name__} holds no tensor")


# ----------------------------------------------------------------------------- the protocol
@runtime_checkable
class Policy(Protocol):
    """A policy the workbench can run and explain.

    `predict` takes uint8 frames (B, H, W, 3) (numpy or tensor; one frame (H, W, 3) is a batch
    of one) and returns float actions (B, 7) in the env's units (delta EE xyz, axis-angle
    rotation, gripper with 1 = open). Give the goals the policy's `conditioning` names:
    `next_obs` (uint8 frames like `rgb`) for a Stage 1 / inverse-dynamics policy, `instruction`
    (one string per frame) for a Stage 2 / BC policy; a policy that reads either picks its mode
    by which is given.

    `input_size` is the (H, W) the policy works at: the native policy refuses other sizes, an
    adapter that resizes (Qwen2.5-VL) accepts any and says what it resizes to; None means the
    policy does not say. `attribution(layer=None)` returns an AttributionSpec for the default
    (or the named) layer, or raises AttributionUnavailable.

    A policy that acts in chunks or reads the robot state (a served one) may also offer
    `episode(instruction)`: an actor whose `act(obs)` takes each step's `Observation` (rgb and
    state) and returns its action; rollouts use it where it is offered. One that reads the
    state sets `reads_state = True`, and its `predict` then takes `state=` (B, S) too."""

    name: str
    conditioning: frozenset[str]
    input_size: tuple[int, int] | None

    def predict(self, rgb, *, instruction: list[str] | None = None,
                next_obs=None) -> np.ndarray: ...

    def attribution(self, layer: str | None = None) -> AttributionSpec: ...


def state_if_read(policy, state):
    """`state` for a policy that reads the robot state (`reads_state`), else None."""
    return state if getattr(policy, "reads_state", False) else None


class AttributionUnavailable(TapError, NotImplementedError):
    """The policy names no layer to attribute to (a plain user callable, say)."""


def as_uint8_frames(frames, name: str = "rgb", size: tuple[int, int] | None = None
                    ) -> np.ndarray:
    """uint8 frames (B, H, W, 3) as a contiguous numpy array; (H, W, 3) becomes a batch of one.
    With `size`, frames must be (H, W) = size. PolicyInputError otherwise."""
    if isinstance(frames, torch.Tensor):
        frames = frames.detach().cpu().numpy()
    arr = np.asarray(frames)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise PolicyInputError(f"{name} must be uint8 frames (B, H, W, 3), got shape "
                               f"{list(arr.shape)}")
    if arr.dtype != np.uint8:
        raise PolicyInputError(f"{name} must be uint8 (B, H, W, 3) frames, got {arr.dtype} "
                               "(float tensors (B, 3, H, W) go to the model itself)")
    if size is not None and tuple(arr.shape[1:3]) != tuple(size):
        raise PolicyInputError(f"{name} frames are {arr.shape[1]}x{arr.shape[2]} but this policy "
                               f"takes {size[0]}x{size[1]}")
    return np.ascontiguousarray(arr)


def parse_size(text: str | None) -> tuple[int, int] | None:
    """A `size=` option, `HxW` or `N`, as (H, W); None when not given."""
    if text is None or text == "":
        return None
    h, _, w = str(text).lower().partition("x")
    try:
        size = (int(h), int(w or h))
    except ValueError:
        size = (0, 0)
    if not all(1 <= n <= MAX_FRAME_SIDE for n in size):
        raise ConfigError(f"size={text!r}: write HxW (or N), each between 1 and {MAX_FRAME_SIDE}")
    return size


def check_goal(policy: Policy, batch: int, instruction, next_obs) -> str:
    """Which goal is given ('next_obs' or 'instruction'), checked against the policy's
    conditioning; instructions must be one non-empty string per frame (a str is broadcast)."""
    if (instruction is None) == (next_obs is None):
        allowed = " or ".join(sorted(policy.conditioning))
        raise PolicyInputError(f"give exactly one goal: {allowed} (policy {policy.name!r})")
    kind = "next_obs" if next_obs is not None else "instruction"
    if kind not in policy.conditioning:
        raise PolicyInputError(f"policy {policy.name!r} reads {', '.join(sorted(policy.conditioning))},"
                               f" not {kind}")
    return kind


def as_instructions(instruction, batch: int) -> list[str]:
    texts = [instruction] * batch if isinstance(instruction, str) else list(instruction)
    if len(texts) != batch:
        raise PolicyInputError(f"{len(texts)} instructions for {batch} frames")
    if any(not isinstance(t, str) for t in texts):
        raise PolicyInputError("instructions must be strings")
    return texts


# ----------------------------------------------------------------------------- registry
Loader = Callable[..., Policy]  # loader(path: str, **options: str) -> Policy
KINDS: dict[str, Loader] = {}
_BUILTIN_MODULES = ("tap_core.policies.native", "tap_core.policies.user",
                    "tap_core.policies.qwen", "tap_core.policies.remote")


def register_kind(name: str) -> Callable[[Loader], Loader]:
    """Decorator: `@register_kind("tap") def load(path, **options) -> Policy`."""
    if not name or not name.replace("_", "").isalnum():
        raise ConfigError(f"policy kind {name!r} must be letters, digits and '_'")

    def deco(fn: Loader) -> Loader:
        KINDS[name] = fn
        return fn

    return deco


def _ensure_builtins() -> None:
    for mod in _BUILTIN_MODULES:  # each registers its kind on import (all import lightly)
        importlib.import_module(mod)


def _entry_point_kinds() -> dict[str, Any]:
    try:
        return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}
    except Exception:  # a broken installed distribution must not break the built-in kinds
        return {}


def kinds() -> list[str]:
    """Every kind a spec may name: built-in ones and those of installed entry points."""
    _ensure_builtins()
    return sorted(set(KINDS) | set(_entry_point_kinds()))


def load_ref(ref: PolicyRef) -> Policy:
    """The Policy of a parsed reference, through its kind's loader (PolicyRef.load calls this;
    the reference's trust and paths are PolicyRef's to check)."""
    _ensure_builtins()
    loader = KINDS.get(ref.kind)
    if loader is None:
        ep = _entry_point_kinds().get(ref.kind)
        if ep is None:
            raise ConfigError(f"unknown policy kind {ref.kind!r} in {str(ref)!r}; allowed: "
                              f"{', '.join(kinds())} (or a package's {ENTRY_POINT_GROUP!r} "
                              "entry point)")
        try:
            loader = ep.load()
        except Exception as err:
            raise ConfigError(f"entry point {ep.name!r} ({ep.value}) of group "
                              f"{ENTRY_POINT_GROUP!r} failed to import: {err}") from err
    try:
        inspect.signature(loader).bind(ref.path, **ref.options)
    except TypeError as err:
        raise ConfigError(f"policy kind {ref.kind!r} does not take these options "
                          f"{sorted(ref.options)}: {err}; see the kind's loader "
                          f"{getattr(loader, '__module__', '')}.{getattr(loader, '__name__', '')}"
                          ) from err
    except ValueError:  # no signature (a builtin): let the call itself decide
        pass
    try:
        policy = loader(ref.path, **ref.options)
    except TapError:
        raise
    except (RuntimeError, ValueError, TypeError, OSError, KeyError, IndexError, AttributeError,
            ImportError, NotImplementedError, OverflowError, AssertionError) as err:
        # a spec is data: what a loader's library raises on options it refuses is named here
        raise ConfigError(f"the policy {ref} could not be loaded: {type(err).__name__}: "
                          f"{str(err).splitlines()[0][:200] if str(err) else 'no message'}"
                          ) from err
    if not isinstance(policy, Policy):
        raise ConfigError(f"kind {ref.kind!r} returned {type(policy).__name__}, which is "
                          "not a tap_core.policies.Policy")
    return policy


def load_policy(spec: str, *, root: str | Path | None = None) -> Policy:
    """Load a policy from its reference (see tap_core.policies.spec). With `root` (a
    workspace folder), its path must lie inside it; `callable:` paths are module names."""
    ref = PolicyRef.parse(spec)
    if not ref.spec:
        raise ConfigError(f"bad policy spec {spec!r}: {SPEC_HELP}; kinds: {', '.join(kinds())}")
    return load_ref(ref.resolve([root]) if root is not None else ref)


# ----------------------------------------------------------------------------- discover
def is_qwen_fast_folder(folder: Path) -> bool:
    """config.json with model_type qwen2_5_vl beside a norm_stats.json."""
    cfg = folder / "config.json"
    if not cfg.is_file() or not (folder / "norm_stats.json").is_file():
        return False
    try:
        return json.loads(cfg.read_text()).get("model_type") == "qwen2_5_vl"
    except (OSError, json.JSONDecodeError, AttributeError):
        return False


def discover(root: str | Path) -> list[tuple[str, str]]:
    """(name, spec) of every policy under `root`, sorted by name; paths relative to root.

    Native checkpoints: *.safetensors with a valid TAP sidecar. Qwen2.5-VL FAST checkpoints:
    folders that `is_qwen_fast_folder` accepts (their shards are not listed again)."""

    root = Path(root)
    if not root.is_dir():
        raise ConfigError(f"workspace folder {root} does not exist")
    found: dict[str, str] = {}
    qwen_dirs = []
    for cfg in sorted(root.rglob("config.json")):
        if is_qwen_fast_folder(cfg.parent):
            qwen_dirs.append(cfg.parent)
            rel = cfg.parent.relative_to(root).as_posix() or "."
            found[rel] = f"qwen_fast:{rel}"
    for weights in sorted(root.rglob("*.safetensors")):
        if weights.name.startswith(".") or any(d in weights.parents for d in qwen_dirs):
            continue
        try:
            read_sidecar(weights)
        except CheckpointError:
            continue
        rel = weights.relative_to(root).as_posix()
        found[rel.removesuffix(".safetensors")] = f"tap:{rel}"
    return sorted(found.items())


__all__ = [
    "Policy", "AttributionSpec", "AttributionUnavailable", "PolicyInputError",
    "GOALS", "NEXT_OBS", "INSTRUCTION", "EITHER", "KINDS", "ENTRY_POINT_GROUP", "register_kind",
    "kinds", "load_policy", "load_ref", "discover", "is_qwen_fast_folder", "PolicyRef",
    "as_uint8_frames", "parse_size", "check_goal", "as_instructions", "first_tensor",
]


_LOCKS: weakref.WeakKeyDictionary[Any, threading.RLock] = weakref.WeakKeyDictionary()
_LOCKS_GUARD = threading.Lock()


def exclusive(policy: Any) -> threading.RLock:
    """The lock of one shared model (a policy's `.model`, else the object itself). Attribution
    hooks the model's layers, and a hook fires on every thread's forward, so the sessions of a
    server that share one cached model run its forwards and attributions one at a time."""
    model = getattr(policy, "model", policy)
    with _LOCKS_GUARD:
        lock = _LOCKS.get(model)
        if lock is None:
            lock = _LOCKS[model] = threading.RLock()
        return lock
