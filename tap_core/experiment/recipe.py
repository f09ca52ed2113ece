"""A run folder's recipe (recipe.json): what its data and checkpoints were made with, recorded
on its first run and checked before a resume, a plan or an export, so a folder is never
described as what it is not."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from tap_core.errors import ConfigError
from tap_core.experiment.config import Experiment

RECIPE_FILE = "recipe.json"  # in the run folder: what its data and checkpoints were made with


def folder_recipe(exp: Experiment) -> dict:
    """What a run folder's data and checkpoints depend on: the scale's name and settings
    (with --p-object's), the data seed and whether one Stage 1 is shared. The options that
    only add work (more training seeds, --phi-only, --grounding) are not part of it."""
    return json.loads(json.dumps({"scale": exp.scale, "scale_config": asdict(exp.scale_config),
                                  "seed": exp.seed, "shared_stage1": exp.shared_stage1}))


def recorded_recipe(root: Path) -> dict | None:
    """The recipe `root` was made with: recipe.json, or for a run made before it existed the
    same fields of its experiment.json (None: a new folder). Both are read as untrusted."""
    for name in (RECIPE_FILE, "experiment.json"):
        path = root / name
        if not path.is_file():
            continue
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ConfigError(f"{path} is not readable JSON ({err}): is {root} an experiment's "
                              "folder?") from err
        if not isinstance(data, dict) or not isinstance(data.get("scale_config"), dict):
            raise ConfigError(f"{path} records no experiment recipe: is {root} an "
                              "experiment's folder?")
        return {"scale": data.get("scale"), "scale_config": data["scale_config"],
                "seed": data.get("seed"), "shared_stage1": data.get("shared_stage1", False)}
    return None


def check_recipe(exp: Experiment, record: bool = False) -> None:
    """Refuse to resume, price or export the run folder with another recipe than it was made
    with (its data and checkpoints would be described as what they are not); with `record`,
    write the recipe of a folder that has none yet. Settings a newer Scale added are not
    compared."""
    recorded, mine = recorded_recipe(exp.root), folder_recipe(exp)
    if recorded is not None:
        theirs = recorded["scale_config"]
        diff = [f"{k} {recorded[k]!r} (asked: {mine[k]!r})" for k in ("scale", "seed",
                "shared_stage1") if recorded[k] != mine[k]]
        diff += [f"{k} {theirs[k]!r} (asked: {v!r})" for k, v in mine["scale_config"].items()
                 if k in theirs and theirs[k] != v]
        if diff:
            raise ConfigError(f"{exp.root} was made with another recipe: "
                              f"{'; '.join(diff[:6])}. Give the options it was made with, "
                              "or a new --out")
    if record and not (exp.root / RECIPE_FILE).is_file():
        exp.root.mkdir(parents=True, exist_ok=True)
        (exp.root / RECIPE_FILE).write_text(json.dumps(mine, indent=1))
