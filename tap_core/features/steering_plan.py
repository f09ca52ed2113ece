"""What `tap features steer` runs: the interventions named on the command line
(LAYER:FEATURE:ALPHA or LAYER:FEATURE:ablate) and the auto-chosen general features, each with
the closed-loop measure its correlation predicts and the sign it predicts; then the paired
effects of every condition on that measure, on success, speed and gripper timing."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from tap_core.errors import ConfigError
from tap_core.features.readers import check_known, served_refusal
from tap_core.features.report import candidates, dictionary, expected_sign, tables
from tap_core.features.steer import MEASURES, Intervention, paired, run
from tap_core.policies.base import load_policy
from tap_core.policies.native import NativePolicy
from tap_core.policies.spec import NATIVE, PolicyRef
from tap_core.workspace import REPO_ROOT

ALWAYS = ("success", "ee_speed", "first_close")  # measures every condition is tested on


def _typical(feats: pd.DataFrame, model: str, layer: str, feature: int) -> pd.Series:
    row = feats[(feats.model == model) & (feats.layer == layer) & (feats.feature == feature)]
    if row.empty:
        raise ConfigError(f"{model} / {layer} has no feature {feature}")
    return row.iloc[0]


def parse_feature(spec: str) -> tuple[str, int, str, float]:
    """LAYER:FEATURE:ALPHA or LAYER:FEATURE:ablate -> (layer, feature, mode, alpha)."""
    parts = spec.split(":")
    if len(parts) != 3 or not parts[1].isdigit():
        raise ConfigError(f"feature {spec!r}: expected LAYER:FEATURE:ALPHA or "
                          "LAYER:FEATURE:ablate")
    layer, feature = check_known(parts[0]), int(parts[1])
    if parts[2] == "ablate":
        return layer, feature, "ablate", 0.0
    try:
        return layer, feature, "add", float(parts[2])
    except ValueError as err:
        raise ConfigError(f"feature {spec!r}: {parts[2]!r} is no number") from err


def plan(folder: str | Path, model: str, specs: Sequence[str], auto: int, alpha: float,
         ablate: bool) -> tuple[list[Intervention], dict[str, list]]:
    """The interventions, and per condition the (measure, sign) its correlation predicts."""
    _, feats = tables(folder)
    out, predicted = [], {}
    for spec in specs:
        layer, f, mode, a = parse_feature(spec)
        row = _typical(feats, model, layer, f)
        out.append(Intervention(layer, f, mode, a, float(row.typical)))
        quantity = row.best_state if row.best_state in MEASURES else None
        if quantity and mode == "add":
            predicted[out[-1].name] = [quantity, expected_sign(row.r_state, a)]
    if auto:
        for _, c in candidates(feats, model, auto).iterrows():
            what = Intervention(c.layer, int(c.feature), "add", alpha, c.typical)
            out.append(what)
            predicted[what.name] = [c.quantity, expected_sign(c.r, alpha)]
            if ablate:
                out.append(Intervention(c.layer, int(c.feature), "ablate", 0.0, c.typical))
                predicted[out[-1].name] = [c.quantity, -expected_sign(c.r, 1.0)]
    if not out:
        raise ConfigError("name a feature to steer (--feature) or ask for --auto N")
    return out, predicted


def checkpoint_path(checkpoint: str | None) -> Path:
    """A dictionary's checkpoint: as written, else relative to the repository."""
    for path in (Path(checkpoint or ""), REPO_ROOT / (checkpoint or "")):
        if checkpoint and path.is_file():
            return path
    raise ConfigError(f"the dictionary's checkpoint {checkpoint!r} is not here")


def policy_of(checkpoint: str | None):
    """The policy a dictionary was learned on: its native checkpoint (`checkpoint_path`) or
    its policy spec (`qwen_fast:`), loaded; a served one (`remote:`) is refused by name
    before it is reached (NotSteerable)."""
    if PolicyRef.is_spec(checkpoint) and PolicyRef.parse(checkpoint).kind != NATIVE:
        ref = PolicyRef.parse(checkpoint)
        if ref.is_remote:
            raise served_refusal(ref.target, ref.path)
        return load_policy(str(checkpoint))
    return NativePolicy.from_checkpoint(checkpoint_path(checkpoint))


def run_plan(folder: str | Path, model: str, conditions: Sequence[Intervention],
             predicted: dict[str, list], tasks: Sequence[str], episodes: int, split: str,
             scenario: str, boot: int, seed: int, max_steps: int | None = None
             ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Run every condition beside the unsteered one; the episode table and the effects (one
    row per condition and measure, the predicted one flagged with its sign)."""
    saes, checkpoint = {}, None
    for layer in {c.layer for c in conditions}:
        saes[layer], meta = dictionary(folder, model, layer)
        checkpoint = meta.get("checkpoint")
    policy = policy_of(checkpoint)
    table = run(policy, saes, conditions, tasks, episodes, split, scenario,
                max_steps=max_steps)
    rows = []
    for what in conditions:
        quantity, sign = predicted.get(what.name, [None, 0])
        for measure in dict.fromkeys([*(x for x in [quantity] if x), *ALWAYS]):
            row = paired(table, what.name, measure, boot, seed)
            row["predicted_sign"] = sign if measure == quantity else 0
            row["as_predicted"] = bool(measure == quantity and sign * row["delta"] > 0
                                       and row["p"] < 0.01)
            rows.append(row)
    return table, pd.DataFrame(rows)
