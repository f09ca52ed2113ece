"""`tap evaluate-stage1`: a Stage 1 checkpoint's inverse-dynamics accuracy on held-out play,
per action dimension, beside the linear oracle's ceiling (tap_core.evaluation.inverse_dynamics).
`--write-sidecar` stores the result under `inverse_dynamics` in the checkpoint's sidecar."""

from __future__ import annotations

import json
import shlex
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated

import tyro

from tap_core import checkpoint
from tap_core.cli._tyro import parse
from tap_core.data.play import PlayConfig
from tap_core.errors import ConfigError
from tap_core.evaluation import inverse_dynamics as idm


@dataclass
class EvaluateStage1Args:
    """Stage 1's R² and error per action dimension on held-out play, beside a linear oracle."""

    checkpoint: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="CHECKPOINT")]
    """a Stage 1 checkpoint (.safetensors, .json or stem)"""
    data: Path  # dataset root holding episodes/ (held-out play, e.g. `tap collect play --seed 777`)
    episodes: int | None = None  # evaluate on the first N episodes (name order); default all
    write_sidecar: bool = False  # store the result under `inverse_dynamics` in the sidecar
    csv: Path | None = None  # also write the table as CSV
    json_out: Annotated[Path | None, tyro.conf.arg(name="json")] = None
    """also write the sidecar summary as JSON"""
    batch_size: int = 64  # transition pairs per forward pass
    boot: int = 200  # bootstrap resamples of the episodes for the 95% intervals
    seed: int = 0  # seed of the bootstrap
    data_command: str | None = None
    """how --data was made (e.g. the `tap collect play ...` line), recorded with the result"""

    def __post_init__(self) -> None:
        for name in ("batch_size", "boot"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, "
                                  f"got {getattr(self, name)}")
        if self.episodes is not None and self.episodes < 2:
            raise ConfigError(f"--episodes must be >= 2 (the oracle holds whole episodes out), "
                              f"got {self.episodes}")


def data_context(root: Path, episodes) -> dict:
    """What the sidecar records about the held-out data: its folder, the seeds its episodes
    were generated with, their sources, and the play settings that differ from PlayConfig's
    defaults (from the play_config.json `tap collect play` writes)."""
    out = {"data": str(root), "episodes": len(episodes),
           "data_seeds": sorted({int(ep.seed) for _, ep in episodes}),
           "sources": dict(Counter(ep.source for _, ep in episodes))}
    manifest = root / "play_config.json"
    if manifest.is_file():
        defaults = json.loads(json.dumps(asdict(PlayConfig())))
        stored = json.loads(manifest.read_text())
        out["play_config_changes"] = {k: v for k, v in stored.items() if defaults.get(k) != v}
    return out


def run(argv: Sequence[str], prog: str) -> int:
    """Evaluate, print the table, write what was asked for."""

    args = parse(EvaluateStage1Args, argv, prog)
    policy = checkpoint.load(args.checkpoint)
    idm.check_stage1(policy, args.checkpoint)
    episodes, skipped = idm.load_episodes(args.data, args.episodes,
                                          image_size=policy.cfg.image_size,
                                          control_hz=idm.policy_control_hz(policy))
    table = idm.evaluate(policy, episodes, batch_size=args.batch_size, n_boot=args.boot,
                         seed=args.seed)
    context = {"command": shlex.join(["tap", "evaluate-stage1", *map(str, argv)]),
               **data_context(args.data, episodes), "boot": args.boot,
               **({"data_command": args.data_command} if args.data_command else {}),
               "step": policy.provenance.get("step")}
    if skipped:
        context["skipped"] = dict(skipped)
    summary = idm.sidecar_summary(table, **context)
    steps = sum(ep.num_steps for _, ep in episodes)
    print(f"{args.checkpoint}: {len(episodes)} episodes, {steps} transitions of {args.data}"
          + (f" ({sum(skipped.values())} skipped: {dict(skipped)})" if skipped else ""))
    print(idm.format_table(table))
    print("oracle: ridge from the state's EE displacement, rotation and gripper opening to "
          "a_t, episode-grouped cross-validation: the learnable ceiling")
    if args.csv:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        table.to_csv(args.csv, index=False)
        print(f"wrote {args.csv}")
    if args.json_out:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(json.dumps(summary, indent=1))
        print(f"wrote {args.json_out}")
    if args.write_sidecar:
        path = checkpoint.update_sidecar(args.checkpoint, idm.SIDECAR_KEY, summary)
        print(f"stored under {idm.SIDECAR_KEY!r} in {path}")
    return 0
