"""How every `tap` subcommand turns argv into its options dataclass with tyro.

Validation stays in the dataclasses' `__post_init__`; tyro would print a ValueError raised
there as a boxed parser error, so the dataclass rule below re-raises the project's errors
untouched and `tap_core.cli.main` prints them as `tap <cmd>: error: ...` (exit 2)."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Sequence
from typing import Annotated, Any, Union

import tyro
from tyro.constructors import ConstructorRegistry, StructConstructorSpec, StructTypeInfo

# tyro's own dataclass rule, wrapped below (it is not re-exported by tyro.constructors)
from tyro.constructors._struct_spec_dataclass import dataclass_rule

from tap_core.errors import TapError

CONFIG = (tyro.conf.EnumChoicesFromValues,)  # --stage inverse_dynamics, not INVERSE_DYNAMICS


class OptionError(TapError):
    """A dataclass refused the parsed options (not a ValueError, so tyro lets it through)."""


def _passing_errors_through(make: Callable[..., Any]) -> Callable[..., Any]:
    def instantiate(*args, **kwargs):
        try:
            return make(*args, **kwargs)
        except TapError as err:
            raise OptionError(str(err)) from err

    return instantiate


def registry() -> ConstructorRegistry:
    """A registry whose dataclasses raise TapError out of tyro instead of a parser box."""
    reg = ConstructorRegistry()

    @reg.struct_rule
    def _checked(info: StructTypeInfo) -> StructConstructorSpec | None:
        spec = dataclass_rule(info)
        if spec is None:
            return None
        return dataclasses.replace(spec, instantiate=_passing_errors_through(spec.instantiate))

    return reg


def parse(kind: Any, argv: Sequence[str], prog: str, reg: ConstructorRegistry | None = None):
    """`kind` (a dataclass or a union of subcommands) from argv; exits 2 on a parse error."""
    return tyro.cli(kind, args=list(argv), prog=prog, config=CONFIG, registry=reg or registry())


def parse_subcommand(commands: dict[str, type], argv: Sequence[str], prog: str):
    """One of `commands` (name -> dataclass), chosen by argv[0]."""
    if len(commands) == 1:  # a union of one is no union: keep the name on the command line
        ((name, kind),) = commands.items()
        if argv and argv[0] == name:
            return parse(kind, argv[1:], f"{prog} {name}")
        if argv and argv[0] in ("-h", "--help"):
            print(f"usage: {prog} {{{name}}} ...\n\n  {name}: {_summary(kind)}")
            raise SystemExit(0)
        raise tyro_error(prog, f"choose a subcommand: {name}")
    kinds = tuple(Annotated[k, tyro.conf.subcommand(n, description=_summary(k))]
                  for n, k in commands.items())
    return parse(tyro.conf.OmitSubcommandPrefixes[Union[kinds]], argv, prog)  # noqa: UP007


def _summary(kind: type) -> str:
    return (kind.__doc__ or "").strip().splitlines()[0] if kind.__doc__ else ""


def tyro_error(prog: str, message: str) -> SystemExit:
    """Print a parser-style error and return the SystemExit(2) to raise."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    return SystemExit(2)
