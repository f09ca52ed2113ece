"""Every model meets the identical scene for each (task, perturbation, seed), whichever worker
process runs the trial: the paired comparison the protocol promises."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tap_core.data.trace import load_trace
from tap_core.evaluation.grids import parse_sweep
from tap_core.evaluation.protocol import EvalConfig
from tap_core.evaluation.runner import evaluate
from tap_core.sim import Perturbation
from tests.evaluation.test_robustness import PUMPKIN, tiny_checkpoint


def _scenes(df, root: Path) -> dict[tuple, tuple[dict[str, tuple], set[str]]]:
    """(model, scenario, seed) -> (each object's position after reset, rounded to 0.1 mm;
    the distractors on the table)."""
    out = {}
    for row in df.itertuples():
        trace = load_trace(root / row.trace)
        poses = {name: tuple(np.round(pos[0], 4)) for name, pos in trace.object_pos.items()}
        distractors = {n for n, role in trace.roles.items() if role == "distractor"}
        out[(row.model, row.scenario, row.seed)] = poses, distractors
    return out


def test_seeded_distractor_sets_are_identical_across_models_and_workers(tmp_path) -> None:
    models = {f"m{i}": str(tiny_checkpoint(tmp_path / f"m{i}", seed=i)) for i in range(2)}
    overrides = parse_sweep("distractors.count=1:2:1")
    cfg = EvalConfig(models=models, tasks=[PUMPKIN], scenarios=list(overrides), trials=3,
                     workers=2, overrides=overrides, keep_videos="none",
                     store_url=f"sqlite:///{tmp_path}/results.db")
    df = evaluate(cfg, progress=False)
    assert len(df) == 2 * 2 * 3
    scenes = _scenes(df, tmp_path)
    for (model, scenario, seed), (poses, distractors) in scenes.items():
        # the scene make_env(task, perturbation, seed) builds: its seed draws the set
        expected = Perturbation(**overrides[scenario]).distractor_names(seed)
        assert distractors == set(expected), (model, scenario, seed)
        if model == "m0":
            assert scenes[("m1", scenario, seed)][0] == poses, (scenario, seed)
