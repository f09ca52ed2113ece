"""The `tap` command. Each subcommand lives in its own module, imported only when named (so
`tap --help` does not import torch), with an options dataclass parsed by tyro and a
`run(argv, prog) -> int`."""

from __future__ import annotations

import importlib
import sys

from tap_core.errors import TapError

# subcommand name -> (module that defines it, one-line summary for `tap --help`)
COMMANDS = {
    "train": ("tap_core.cli.train", "train Stage 1 (inverse_dynamics) or Stage 2 / BC"),
    "evaluate": ("tap_core.cli.evaluate", "roll out checkpoints under scenarios; store results"),
    "evaluate-stage1": ("tap_core.cli.evaluate_stage1", "Stage 1's held-out R² beside its oracle"),
    "experiment": ("tap_core.cli.experiment", "collect, train Stage 1 / Stage 2 / BC, evaluate"),
    "report": ("tap_core.cli.report", "our evaluation tables beside the paper's (Markdown)"),
    "bench": ("tap_core.cli.bench", "measure speed figures and write JSON"),
    "collect": ("tap_core.cli.collect", "generate random play or expert episodes"),
    "figures": ("tap_core.cli.figures", "export publication figures"),
    "labels": ("tap_core.cli.labels", "import, export and summarise failure labels"),
    "sweep": ("tap_core.cli.sweep", "Stage 1 x Stage 2 budget sweep, evaluated per cell"),
    "data": ("tap_core.cli.data", "LeRobot v3.0 datasets in and out"),
    "traces": ("tap_core.cli.traces", "add each step's physics state to older traces"),
    "probe": ("tap_core.cli.probe", "representation probes, CKA and weight distances"),
    "serve": ("tap_core.cli.serve", "serve a policy over the openpi websocket protocol"),
    "forecast": ("tap_core.cli.forecast", "failure forecasts: train, evaluate, report detectors"),
    "features": ("tap_core.cli.features", "sparse dictionaries of a policy's layers; steering"),
}


def usage() -> str:
    """`tap --help`: the commands and what each does."""
    width = max(map(len, COMMANDS))
    lines = [f"  {name.ljust(width)}  {summary}" for name, (_, summary) in COMMANDS.items()]
    return ("usage: tap {" + ",".join(COMMANDS) + "} ...\n\nTAP Workbench command line\n\n"
            "commands:\n" + "\n".join(lines) + "\n\n`tap <command> --help` gives the details.")


def main(argv: list[str] | None = None) -> int:
    """Run `tap ARGV`; 0 on success, 2 on bad input (one `tap <cmd>: error: ...` line)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] in (["-h"], ["--help"]):
        print(usage())
        return 0
    if not argv or argv[0] not in COMMANDS:
        given = f"unknown command {argv[0]!r}" if argv else "give a command"
        print(usage() + f"\ntap: error: {given}; choose from {', '.join(COMMANDS)}",
              file=sys.stderr)
        return 2
    name = argv[0]
    try:
        module = importlib.import_module(COMMANDS[name][0])
        return int(module.run(argv[1:], f"tap {name}") or 0)
    except TapError as err:
        print(f"tap {name}: error: {err}", file=sys.stderr)
        return 2
