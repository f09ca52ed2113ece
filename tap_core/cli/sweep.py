"""`tap sweep`: the Stage 1 x Stage 2 budget sweep.

The options are SweepConfig's fields (tap_core/scaling/budget_sweep.py) plus --set; integers
may be typed as step counts (500, 2000 or 2k)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass, field

import tyro
from tyro.constructors import ConstructorRegistry, PrimitiveConstructorSpec, PrimitiveTypeInfo

from tap_core.cli._tyro import parse, registry
from tap_core.errors import ConfigError
from tap_core.scaling import budget_sweep, table
from tap_core.scaling.budget_sweep import SweepConfig


def parse_steps(text: str) -> int:
    """A step count as typed: 500, 2000 or 2k."""
    try:
        value = float(text[:-1]) * 1000 if text.lower().endswith("k") else float(text)
    except ValueError as err:
        raise ConfigError(f"{text!r} is not a step count (e.g. 500 or 2k)") from err
    if value < 0 or value != int(value):
        raise ConfigError(f"{text!r} is not a whole, non-negative step count")
    return int(value)


def parse_option(text: str) -> tuple[str, object]:
    """A `KEY=VALUE` training option; VALUE is read as JSON when it parses, else as text."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ConfigError(f"--set {text!r} is not KEY=VALUE (e.g. --set lr=3e-4)")
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value


def _step_counts() -> ConstructorRegistry:
    """The CLI registry, with integers read by parse_steps (so `--stage1-steps 500 1k`)."""
    reg = registry()

    @reg.primitive_rule
    def _steps(info: PrimitiveTypeInfo) -> PrimitiveConstructorSpec | None:
        if info.type is not int:
            return None
        return PrimitiveConstructorSpec(
            nargs=1, metavar="INT", instance_from_str=lambda args: parse_steps(args[0]),
            is_instance=lambda value: isinstance(value, int),
            str_from_instance=lambda value: [str(value)])

    return reg


@dataclass
class SweepArgs:
    """Stage 1 x Stage 2 budget sweep, evaluated per cell."""

    config: tyro.conf.OmitArgPrefixes[SweepConfig]
    set: tyro.conf.UseAppendAction[list[str]] = field(default_factory=list)
    """another TrainConfig field for every run, KEY=VALUE: --set lr=3e-4 --set augment=true"""

    def sweep_config(self) -> SweepConfig:
        """The config with the --set options; its data folders must exist."""
        options = dict(parse_option(text) for text in self.set)
        cfg = dataclasses.replace(self.config, train_options=options)
        for path in (*cfg.data_play, *cfg.data_expert):
            if not path.is_dir():
                raise ConfigError(f"data folder {path} does not exist")
        return cfg


def run(argv: Sequence[str], prog: str) -> int:
    """Run the sweep and print its summary."""
    cfg = parse(SweepArgs, argv, prog, _step_counts()).sweep_config()
    budget_sweep.check_protocol(cfg)  # before hours of training, not after
    grid = budget_sweep.run_sweep(cfg)
    print(f"wrote {cfg.csv} ({len(grid)} cells)")
    for line in table.describe(table.summarize(grid)):
        print("  " + line.replace("**", ""))
    return 0
