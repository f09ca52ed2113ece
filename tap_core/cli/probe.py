"""`tap probe`: representation probes of checkpoints on a workspace's episodes (ridge probes
with episode-grouped cross-validation and bootstrap intervals, within-task linear CKA, and
per-module weight distances), written as CSV and a figure."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch
import tyro
from tqdm import tqdm

from tap_core import checkpoint
from tap_core.attention import probes
from tap_core.cli._tyro import parse
from tap_core.data.episode import read_episode
from tap_core.errors import ConfigError
from tap_core.inventory import ID_COLUMN, RULE_COLUMN, stage1_quality
from tap_core.model import TapPolicy
from tap_core.plotting import figure_bytes


@dataclass
class ProbeArgs:
    """Probe what checkpoints' features encode, on episodes with segmentation."""

    checkpoints: tyro.conf.Positional[list[str]]
    """NAME=PATH of native checkpoints (e.g. stage1=fixtures/checkpoints/stage1.safetensors);
    NAME=random:PATH is PATH's architecture freshly initialised (seed 0), the floor"""
    episodes: Path = Path("fixtures/datasets")  # folder holding episodes/
    out: Path = Path("probes")  # folder for probes.csv, cka.csv, weights.csv, probes.png
    max_episodes: int = 40  # instructed episodes with segmentation, in name order
    boot: int = 1000  # bootstrap resamples of the held-out episodes
    reference: list[str] = field(default_factory=list)
    """NAME=PATH weights to measure each checkpoint's distance from (its init or parent)"""


def _named(pairs: list[str], what: str) -> dict[str, str]:
    out = {}
    for pair in pairs:
        name, sep, path = pair.partition("=")
        if not sep or not name or not path:
            raise ConfigError(f"{what} {pair!r}: expected NAME=PATH")
        out[name] = path
    return out


def _load(path: str):
    """A checkpoint, or with `random:` its architecture freshly initialised (seed 0)."""


    if not path.startswith("random:"):
        return checkpoint.load(path)
    trained = checkpoint.load(path[len("random:"):])
    torch.manual_seed(0)
    fresh = TapPolicy(trained.cfg, trained.vocab)
    fresh.stage = trained.stage
    fresh.load_state_dict({k: v for k, v in trained.state_dict().items()
                           if k.startswith("action_")}, strict=False)
    return fresh


def run(argv: Sequence[str], prog: str) -> int:
    """Load the checkpoints and episodes, probe, write the tables and the figure."""

    args = parse(ProbeArgs, argv, prog)
    models = {n: _load(p) for n, p in _named(args.checkpoints, "checkpoint").items()}
    paths = probes.probe_episodes(args.episodes)
    if len(paths) < 2:
        raise ConfigError(f"{args.episodes}: {len(paths)} instructed episodes with "
                          "segmentation; a probe holds whole episodes out and needs 2 or more")
    episodes = [(p.name, read_episode(p)) for p in paths[:args.max_episodes]]
    for policy in models.values():
        policy.eval()
    bar = tqdm(total=len(models), desc="features", unit="model")
    feats = probes.model_features(models, episodes, progress=lambda *_: bar.update())
    bar.close()
    table = probes.probe_table(feats, episodes, n_boot=args.boot)
    cka = probes.cka_table(feats, episodes)
    refs = {n: _load(p) for n, p in _named(args.reference, "reference").items()}
    weights = [{"model": m, "reference": r, **probes.weight_distance(models[m], ref)}
               for m in models for r, ref in refs.items() if r != m]
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "probes.csv", index=False)
    cka.to_csv(args.out / "cka.csv", index=False)
    if weights:
        pd.DataFrame(weights).to_csv(args.out / "weights.csv", index=False)
    (args.out / "probes.png").write_bytes(figure_bytes(probes.probe_figure(table), "png"))
    frames = int(np.sum([ep.num_steps for _, ep in episodes]))
    print(f"{len(models)} models, {len(episodes)} episodes, {frames} frames")
    shown = probes.phi_r2_table(table)
    print("held-out R² of phi's pooled map (episode-grouped):")
    print(shown.round(3).to_string())
    print(cka.round(3).to_string(index=False))
    for name, path in _named(args.checkpoints, "checkpoint").items():
        meta = {} if path.startswith("random:") else checkpoint.read_sidecar(path)
        if meta.get("stage") == "inverse_dynamics":  # Stage 1's own objective, as measured
            quality = stage1_quality(meta)
            print(f"{name}: held-out inverse dynamics R² dx/dy/dz (oracle): "
                  + (quality[ID_COLUMN] or "not measured (tap evaluate-stage1 --write-sidecar)")
                  + f"; {quality[RULE_COLUMN]}")
    print(f"wrote {args.out}/probes.csv, cka.csv{', weights.csv' if weights else ''}, probes.png")
    return 0
