"""Any Python callable as a policy (spec kind `callable`).

    callable:MODULE:ATTR[@ARG][?name=...&size=HxW&conditioning=next_obs,instruction]

MODULE is imported (it must be importable: installed, or on sys.path), ATTR looked up (dots
allowed: `Class.factory`). Then:

- if ATTR is already a `Policy` (an object with predict, name, conditioning, input_size,
  attribution), it is used as is;
- otherwise ATTR is a factory, called as `ATTR(ARG)` when `@ARG` is given (a weights path, say)
  or `ATTR()` without; it returns either a `Policy`, or a plain callable
  `f(rgb_uint8, instruction=None, next_obs=None) -> (B, 7)` in env units, which is wrapped in
  a `CallablePolicy` (no attribution: `attribution()` raises AttributionUnavailable).

A wrapped callable's conditioning / input size / name come from the spec's options, else from
attributes of the same names on the callable, else: either goal, any size, ATTR's name.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

import numpy as np

from tap_core.errors import ConfigError
from tap_core.policies.base import (
    EITHER,
    GOALS,
    AttributionUnavailable,
    Policy,
    PolicyInputError,
    as_uint8_frames,
    check_goal,
    exclusive,
    parse_size,
    register_kind,
)


class CallablePolicy:
    """A plain function `f(rgb_uint8, instruction=None, next_obs=None) -> (B, 7)` as a Policy."""

    def __init__(self, fn: Callable, name: str | None = None,
                 conditioning: frozenset[str] | None = None,
                 input_size: tuple[int, int] | None = None):
        if not callable(fn):
            raise ConfigError(f"CallablePolicy needs a callable, got {type(fn).__name__}")
        self.fn = fn
        self.name = name or getattr(fn, "name", None) or getattr(fn, "__name__", "callable")
        cond = conditioning or getattr(fn, "conditioning", None) or EITHER
        self.conditioning = frozenset(cond)
        bad = sorted(self.conditioning - set(GOALS))
        if bad or not self.conditioning:
            raise ConfigError(f"conditioning {sorted(self.conditioning)} must be a non-empty "
                              f"subset of {', '.join(GOALS)}")
        self.input_size = input_size or getattr(fn, "input_size", None)

    def __repr__(self) -> str:
        return f"CallablePolicy({self.name!r}, conditioning={sorted(self.conditioning)})"

    def predict(self, rgb, *, instruction=None, next_obs=None) -> np.ndarray:
        frames = as_uint8_frames(rgb, "rgb", self.input_size)
        kind = check_goal(self, frames.shape[0], instruction, next_obs)
        kwargs = {}
        if kind == "next_obs":
            kwargs["next_obs"] = as_uint8_frames(next_obs, "next_obs", frames.shape[1:3])
        else:
            kwargs["instruction"] = ([instruction] * frames.shape[0]
                                     if isinstance(instruction, str) else list(instruction))
        with exclusive(self):
            out = self.fn(frames, **kwargs)
        if hasattr(out, "detach"):
            out = out.detach().cpu().numpy()
        out = np.asarray(out, dtype=np.float32)
        if out.shape != (frames.shape[0], 7):
            raise PolicyInputError(f"policy {self.name!r} returned actions of shape "
                                   f"{list(out.shape)}, expected [{frames.shape[0]}, 7]")
        return out

    def attribution(self, layer: str | None = None):
        raise AttributionUnavailable(
            f"policy {self.name!r} is a plain callable and names no layer, so gradient "
            "attributions (Grad-CAM) are unavailable; return an object with an attribution() "
            "method (see tap_core.policies.Policy) to enable them")


def resolve_object(target: str):
    """`module:attr` (attr may be dotted) -> the object; ConfigError on anything else."""
    module_name, sep, attr = target.partition(":")
    if not sep or not module_name or not attr:
        raise ConfigError(f"callable spec {target!r} must be MODULE:ATTR[@ARG], e.g. "
                          "callable:my_pkg.policies:load@/path/to/weights")
    try:
        obj = importlib.import_module(module_name)
    except ImportError as err:
        raise ConfigError(f"cannot import module {module_name!r} named in {target!r}: {err}") \
            from err
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError as err:
            raise ConfigError(f"module {module_name!r} has no attribute {attr!r}") from err
    return obj


def parse_conditioning(text: str | None) -> frozenset[str] | None:
    if text is None or text == "":
        return None
    cond = frozenset(t.strip() for t in text.split(",") if t.strip())
    bad = sorted(cond - set(GOALS))
    if bad or not cond:
        raise ConfigError(f"conditioning {text!r}: allowed values {', '.join(GOALS)} "
                          "(comma-separated)")
    return cond


@register_kind("callable")
def load_callable(path: str, name: str | None = None, size: str | None = None,
                  conditioning: str | None = None) -> Policy:
    """`callable:MODULE:ATTR[@ARG][?name=&size=HxW&conditioning=...]`: see the module docstring."""
    target, at, arg = path.partition("@")
    obj = resolve_object(target)
    if isinstance(obj, Policy) and not isinstance(obj, type):
        return obj
    if not callable(obj):
        raise ConfigError(f"{target!r} is neither a Policy nor callable")
    try:
        made = obj(arg) if at else obj()
    except TypeError as err:
        raise ConfigError(f"factory {target!r} could not be called as "
                          f"{target.split(':')[1]}({'ARG' if at else ''}): {err}; a factory takes "
                          "the @ARG of the spec (or nothing) and returns a Policy or a "
                          "predict function") from err
    if isinstance(made, Policy):
        return made
    if not callable(made):
        raise ConfigError(f"factory {target!r} returned {type(made).__name__}: neither a Policy "
                          "nor a callable f(rgb_uint8, instruction=None, next_obs=None)")
    return CallablePolicy(made, name=name or getattr(made, "__name__", None) or target,
                          conditioning=parse_conditioning(conditioning),
                          input_size=parse_size(size))


__all__ = ["CallablePolicy", "load_callable", "resolve_object",
           "parse_conditioning"]
