"""Perturbation grids: `parse_sweep("camera.azimuth=-30:30:10")` turns a grid over one
perturbation dimension into evaluation scenarios, one per grid point, named `dim=value`."""

from __future__ import annotations

import re
from dataclasses import asdict
from typing import Any

import numpy as np

from tap_core.errors import ConfigError, TapError
from tap_core.sim.perturb import DIMENSIONS, LEVEL_DIMENSIONS, Perturbation, level_perturbation

# ----------------------------------------------------------------------------- sweep specs
# dotted sweep name -> (Perturbation field, value type), from the one table of ranges
SWEEP_DIMENSIONS: dict[str, tuple[str, type]] = {d.dotted: (d.field, d.kind) for d in DIMENSIONS}


MAX_POINTS = 41


_LEVEL_SUFFIX = ".level"


def sweep_dimensions() -> list[str]:
    """Every name `parse_sweep` accepts: the dotted fields and `<dimension>.level` (1-5)."""
    return [*SWEEP_DIMENSIONS, *(f"{d}{_LEVEL_SUFFIX}" for d in LEVEL_DIMENSIONS)]


def perturbation_fields(p: Any) -> dict[str, Any]:
    """The fields of a Perturbation that differ from the standard scene: `Perturbation(**f)`
    rebuilds it, and the results store keeps them as JSON (tuples become lists)."""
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
        span = (stop - start) / step
        if not np.isfinite(span) or span > MAX_POINTS:
            raise ConfigError(f"sweep {dim}={text} has more than {MAX_POINTS} points; use a "
                              "larger step")
        count = int(np.floor(span + 1e-9)) + 1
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


def on_scene(overrides: dict[str, dict[str, Any]], base: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """A grid's points on another scene than the training one (`base`, Perturbation fields):
    each field the grid varies is the point's, every other the scene's. ConfigError when a
    point does not make a scene (distractors by name and by count, say)."""
    default = asdict(Perturbation())
    swept = {k for p in overrides.values() for k in p}  # a point lists what differs from default
    out = {}
    for name, point in overrides.items():
        fields = {**base, **{k: point.get(k, default[k]) for k in swept}}
        try:
            out[name] = perturbation_fields(Perturbation(**fields))
        except TapError as err:
            raise ConfigError(f"sweep point {name} on the scene shown: {err}") from None
    return out
