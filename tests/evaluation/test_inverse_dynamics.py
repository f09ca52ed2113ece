"""Stage 1's own objective, measured: R², error and the linear oracle on synthetic episodes with a
known answer, the sidecar entry, `tap evaluate-stage1`, and `until_r2` ending training early."""

from __future__ import annotations

import hashlib
import json
import shlex

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tap_core import checkpoint, inventory
from tap_core.cli import main
from tap_core.data.episode import Episode, write_episode
from tap_core.errors import CheckpointError, ConfigError
from tap_core.evaluation import inverse_dynamics as idm
from tap_core.model import Stage, TapConfig, TapPolicy
from tap_core.policies.spec import PolicyRef
from tap_core.train import TrainConfig, r2_reached, run_training
from tests.conftest import SMALL_MODEL, square_episode


def synthetic_episode(index: int, rng: np.random.Generator, steps: int = 30,
                      state_noise: float = 0.0, tilt: float = 0.02) -> Episode:
    """Frames that name (episode, t) in their first pixel; states that move exactly by the action
    (plus `state_noise` times the action's own spread, on the translation); roll and pitch
    actions of spread `tilt` (rad)."""
    actions = np.column_stack([rng.normal(0, 0.01, (steps, 3)), rng.normal(0, tilt, (steps, 2)),
                               rng.normal(0, 0.02, steps),
                               rng.integers(0, 2, steps)]).astype(np.float32)
    frames = np.zeros((steps + 1, 8, 8, 3), np.uint8)
    frames[:, 0, 0, 0], frames[:, 0, 0, 1] = index, np.arange(steps + 1)
    states = np.zeros((steps + 1, 13))
    rot = Rotation.identity()
    states[0, 6] = 0.037
    for t in range(steps):
        noise = rng.normal(0, 0.01 * state_noise, 3)
        states[t + 1, :3] = states[t, :3] + actions[t, :3] + noise
        rot = Rotation.from_rotvec(actions[t, 3:6]) * rot
        states[t + 1, 3:6] = rot.as_rotvec()
        states[t + 1, 6] = 0.037 * actions[t, 6]
    return Episode(frames=frames, actions=actions, states=states.astype(np.float32),
                   seed=100 + index)


def episodes(n: int = 8, **kw) -> list[tuple[str, Episode]]:
    rng = np.random.default_rng(0)
    return [(f"ep-{i:02d}", synthetic_episode(i, rng, **kw)) for i in range(n)]


class LookupPolicy:
    """A 'Stage 1 policy' that returns the true a_t, read off the (episode, t) its frames name:
    any pairing or ordering slip in the batching shows as a wrong action."""

    stage = Stage.INVERSE_DYNAMICS

    def __init__(self, eps, constant: bool = False):
        self.actions = [ep.actions for _, ep in eps]
        self.mean = np.concatenate(self.actions).mean(0)
        self.constant = constant
        self.batches: list[int] = []

    def predict(self, obs, *, next_obs):
        self.batches.append(len(obs))
        ep = torch.round(obs[:, 0, 0, 0] * 255).long()
        t = torch.round(obs[:, 1, 0, 0] * 255).long()
        assert torch.equal(torch.round(next_obs[:, 1, 0, 0] * 255).long(), t + 1)
        assert torch.equal(torch.round(next_obs[:, 0, 0, 0] * 255).long(), ep)
        if self.constant:
            return torch.as_tensor(np.tile(self.mean, (len(obs), 1)))
        return torch.as_tensor(np.stack([self.actions[e][s] for e, s in zip(ep, t, strict=True)]))


def test_true_actions_give_r2_one_and_zero_error_and_the_oracle_its_ceiling():
    eps = episodes()
    policy = LookupPolicy(eps)
    table = idm.evaluate(policy, eps, batch_size=17, n_boot=50, progress=False).set_index("dim")
    assert sum(policy.batches) == 8 * 30 and max(policy.batches) == 17  # batched across episodes
    dims = list(idm.ACTION_NAMES)
    assert np.allclose(table.loc[dims, "r2"], 1.0)
    assert np.allclose(table.loc[dims, "median_abs_error"], 0.0, atol=1e-6)
    assert table.loc["translation", "r2"] == pytest.approx(1.0)
    assert table.loc["translation", "median_abs_error"] == pytest.approx(0.0, abs=1e-6)
    # states move exactly by the action: the ridge oracle recovers it
    assert (table.loc[dims, "oracle_r2"] > 0.98).all(), table["oracle_r2"]
    # median step in display units: |N(0, 1 cm)| has median 6.7 mm
    assert table.loc["dx", "unit"] == "mm" and 5 < table.loc["dx", "median_step"] < 9
    assert table.loc["rz", "unit"] == "deg" and table.loc["gripper", "unit"] == "cmd"


def test_a_constant_policy_has_r2_zero():
    eps = episodes()
    table = idm.evaluate(LookupPolicy(eps, constant=True), eps, n_boot=20,
                         progress=False).set_index("dim")
    assert np.allclose(table.loc[list(idm.ACTION_NAMES), "r2"], 0.0, atol=1e-6)
    assert table.loc["translation", "median_abs_error"] > 5  # mm


def test_the_oracle_falls_with_noise_in_the_displacement():
    """States off the action by noise of the action's own spread: R² of the ridge ~ 1/2."""
    table = idm.evaluate(LookupPolicy(episodes()), episodes(state_noise=1.0), n_boot=20,
                         progress=False).set_index("dim")
    assert (table.loc[["dx", "dy", "dz"], "oracle_r2"].between(0.3, 0.7)).all(), table
    assert table.loc["rz", "oracle_r2"] > 0.98  # rotation untouched


def test_a_dimension_without_spread_has_no_r2():
    """Play never tilts the gripper: roll / pitch vary by float noise, and get no R² (model's
    nor oracle's), as a constant one; the pooled translation row is unaffected."""
    eps = episodes(tilt=1e-8)
    table = idm.evaluate(LookupPolicy(eps, constant=True), eps, n_boot=20,
                         progress=False).set_index("dim")
    for dim in ("rx", "ry"):
        assert table.loc[dim, ["r2", "r2_lo", "r2_hi", "oracle_r2"]].isna().all()
    assert np.isfinite(table.loc[["rz", "translation"], ["r2", "oracle_r2"]]).all().all()
    assert "n/a (no spread)" in idm.format_table(table.reset_index())


def test_wrong_stage_and_no_episodes_are_refused(tmp_path):
    bc = LookupPolicy(episodes(2))
    bc.stage = Stage.BEHAVIOR_CLONING
    with pytest.raises(idm.WrongStageError, match="inverse_dynamics"):
        idm.evaluate(bc, episodes(2), progress=False)
    with pytest.raises(idm.NoEpisodesError, match="2 or more"):
        idm.evaluate(LookupPolicy(episodes(1)), episodes(1), progress=False)
    (tmp_path / "empty" / "episodes").mkdir(parents=True)
    with pytest.raises(idm.NoEpisodesError, match="holds none"):
        idm.load_episodes(tmp_path / "empty")
    write_episode(tmp_path / "small", episodes(1)[0][1], name="a")
    with pytest.raises(idm.NoEpisodesError, match="image size"):
        idm.load_episodes(tmp_path / "small", image_size=32)
    assert issubclass(idm.WrongStageError, CheckpointError)


def _stage1(path, stage=Stage.INVERSE_DYNAMICS):
    torch.manual_seed(0)
    policy = TapPolicy(TapConfig(**SMALL_MODEL))
    policy.stage = stage
    return checkpoint.save(policy, path, {"command": "test", "step": 0})


def test_sidecar_round_trip_keeps_weights_and_fingerprint(tmp_path):
    weights = _stage1(tmp_path / "s1")
    before = hashlib.sha256(weights.read_bytes()).hexdigest()
    fingerprint = PolicyRef.parse(str(weights)).fingerprint()
    table = idm.evaluate(LookupPolicy(episodes()), episodes(), n_boot=20, progress=False)
    summary = idm.sidecar_summary(table, command="tap evaluate-stage1 x", data_seeds=[777])
    checkpoint.update_sidecar(tmp_path / "s1", idm.SIDECAR_KEY, summary)
    meta = checkpoint.read_sidecar(weights)
    assert meta[idm.SIDECAR_KEY] == json.loads(json.dumps(summary))
    assert meta[idm.SIDECAR_KEY]["dims"]["dx"]["r2"] == pytest.approx(1.0)
    assert meta[idm.SIDECAR_KEY]["data_seeds"] == [777]
    assert meta["provenance"] == {"command": "test", "step": 0}  # the rest untouched
    assert hashlib.sha256(weights.read_bytes()).hexdigest() == before
    assert PolicyRef.parse(str(weights)).fingerprint() == fingerprint
    checkpoint.load(weights)  # still loads (checksum and all)
    with pytest.raises(CheckpointError, match="written by checkpoint.save"):
        checkpoint.update_sidecar(weights, "provenance", {})
    with pytest.raises(CheckpointError, match="JSON"):
        checkpoint.update_sidecar(weights, "x", {"nan": float("nan")})
    assert not list(tmp_path.glob(".*.tmp"))


def test_cli_on_tiny_episodes(tmp_path, capsys):
    rng = np.random.default_rng(1)
    data = tmp_path / "play"
    for i in range(3):
        write_episode(data, square_episode(rng, steps=6), name=f"play-{i}")
    weights = _stage1(tmp_path / "s1")
    csv, js = tmp_path / "t.csv", tmp_path / "t.json"
    argv = ["evaluate-stage1", str(weights), "--data", str(data), "--write-sidecar",
            "--csv", str(csv), "--json", str(js), "--boot", "10", "--batch-size", "4",
            "--data-command", "made by hand"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "3 episodes, 18 transitions" in out and "translation" in out and "oracle" in out
    entry = checkpoint.read_sidecar(weights)[idm.SIDECAR_KEY]
    assert shlex.split(entry["command"]) == ["tap", *argv]
    assert entry["episodes"] == 3 and entry["transitions"] == 18
    assert len(entry["data_seeds"]) == 3 and entry["sources"] == {"play": 3}
    assert entry["data_command"] == "made by hand"
    assert entry["dims"]["dx"]["oracle_r2"] > 0.9  # the squares' states move by the action
    assert entry["dims"]["dz"]["r2"] is None  # a constant action has no R²
    assert json.loads(js.read_text()) == entry
    assert len(csv.read_text().splitlines()) == 1 + 8
    # --episodes takes the first N; a BC checkpoint and an empty folder are refused by name
    assert main(argv[:4] + ["--episodes", "2", "--boot", "5"]) == 0
    assert "2 episodes, 12 transitions" in capsys.readouterr().out
    bc = _stage1(tmp_path / "bc", Stage.BEHAVIOR_CLONING)
    assert main(["evaluate-stage1", str(bc), "--data", str(data)]) == 2
    assert "Stage 1" in capsys.readouterr().err
    (tmp_path / "none" / "episodes").mkdir(parents=True)
    assert main(["evaluate-stage1", str(weights), "--data", str(tmp_path / "none")]) == 2
    assert "no episode" in capsys.readouterr().err


def test_until_r2_is_validated():
    for kw, match in [({"until_r2": 1.5}, r"\(0, 1\)"),
                      ({"until_r2": 0.5, "stage": "behavior_cloning"}, "Stage 1"),
                      ({"until_r2": 0.5, "val_fraction": 0.0}, "val_fraction")]:
        with pytest.raises(ConfigError, match=match):
            TrainConfig(data=["x"], **kw)
    assert r2_reached({"dx": 0.6, "dy": 0.7, "dz": float("nan")}, 0.5)
    assert not r2_reached({"dx": 0.4, "dy": 0.7, "dz": 0.9}, 0.5)
    assert not r2_reached({"dx": float("nan")}, 0.5)


def _train(square_data, out, **kw):
    cfg = TrainConfig(stage="inverse_dynamics", data=[str(square_data)], out=str(out),
                      batch_size=32, lr=3e-3, model=SMALL_MODEL, seed=0, augment=False,
                      val_samples=64, **kw)
    return run_training(cfg, progress=False)[1]


def _lines(out):
    return [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]


def test_until_r2_stops_training_once_reached(square_data, tmp_path, monkeypatch):
    """The toy Stage 1 sits on a plateau for ~400 steps before it learns (too slow for a unit
    test), so the R² the run sees is scripted here: 0.1, 0.2, ... from the third evaluation on;
    `validate`'s own R² is checked against the evaluation's in the next test."""
    import tap_core.train as train_mod

    real, seen = train_mod.validate, []

    def scripted(policy, val_ds, cfg, r2=False):
        loss, scores = real(policy, val_ds, cfg, r2)
        seen.append(scores)
        k = len(seen)
        return loss, {"dx": 0.1 * k, "dy": 0.5, "dz": float("nan")}

    monkeypatch.setattr(train_mod, "validate", scripted)
    final = _train(square_data, tmp_path / "r2", steps=200, eval_every=5, until_r2=0.35)
    lines = _lines(tmp_path / "r2")
    prov = checkpoint.read_sidecar(final)["provenance"]
    assert [x["step"] for x in lines] == [5, 10, 15, 20]  # dx 0.1 .. 0.4: stops at 0.4
    assert prov["stopped_by"] == "until_r2" and prov["step"] == 20
    assert prov["val_r2"] == {"dx": 0.4, "dy": 0.5, "dz": None}
    assert lines[-1]["val_r2"] == prov["val_r2"] and prov["train_config"]["until_r2"] == 0.35
    assert inventory.stopping_rule_text(checkpoint.read_sidecar(final)) == (
        "R² 0.35: the rule, at step 20 (0.40/0.50/?)")  # as the Home page lists it
    assert set(seen[0]) == {"dx", "dy", "dz"}  # the real R² was computed too
    step20 = checkpoint.load(tmp_path / "r2" / "step-00000020.safetensors").state_dict()
    assert all(torch.equal(v, step20[k]) for k, v in checkpoint.load(final).state_dict().items())


def test_validation_r2_is_the_evaluations_r2(square_data):
    from tap_core.data.batches import get_batch
    from tap_core.data.datasets import InverseDynamicsDataset
    from tap_core.seeding import rng
    from tap_core.train import validate

    cfg = TrainConfig(data=[str(square_data)], val_samples=50, batch_size=16, until_r2=0.5)
    ds = InverseDynamicsDataset(square_data, image_size=32)
    torch.manual_seed(0)
    policy = TapPolicy(TapConfig(**SMALL_MODEL))
    policy.action_low.fill_(-4.0)
    policy.action_high.fill_(4.0)
    loss, scores = validate(policy, ds, cfg, r2=True)
    idx = rng(cfg.seed, 999).permutation(len(ds))[:50]
    obs, nxt, act = get_batch(ds, idx, "inverse_dynamics")
    with torch.no_grad():
        pred = policy.predict(obs, next_obs=nxt).double().numpy()
    want = idm.r2_per_dim(act.double().numpy(), pred)
    assert scores["dx"] == pytest.approx(want[0]) and scores["dy"] == pytest.approx(want[1])
    assert np.isnan(scores["dz"]) and np.isfinite(loss)
    assert validate(policy, ds, cfg)[1] is None


def test_steps_bound_a_run_that_does_not_reach_until_r2(square_data, tmp_path):
    final = _train(square_data, tmp_path / "b", steps=20, eval_every=10, until_r2=0.99)
    prov = checkpoint.read_sidecar(final)["provenance"]
    assert prov["stopped_by"] == "steps" and prov["step"] == 20
    assert inventory.stopping_rule_text(checkpoint.read_sidecar(final)).startswith(
        "R² 0.99: not met by the 20-step bound (")
    assert [x["step"] for x in _lines(tmp_path / "b")] == [10, 20]
    # without until_r2 nothing changes: no R² in the metrics, no stop record
    plain = _train(square_data, tmp_path / "p", steps=10, eval_every=10)
    assert "stopped_by" not in checkpoint.read_sidecar(plain)["provenance"]
    assert inventory.stopping_rule_text(checkpoint.read_sidecar(plain)) == "no R² rule: 10 steps"
    assert "val_r2" not in _lines(tmp_path / "p")[0]


def test_the_check_noise_script_reproduces_the_runs_own_check(square_data, tmp_path, capsys):
    """scripts/until_r2_check_noise.py rebuilds the run's validation split from the sidecar:
    on the check's fixed transitions it reads what the run's last check logged, and a random
    subset of the whole split scatters around the whole split's R²."""
    import importlib.util
    from pathlib import Path

    final = _train(square_data, tmp_path / "r", steps=10, eval_every=10, until_r2=0.99)
    spec = importlib.util.spec_from_file_location(
        "until_r2_check_noise", Path(__file__).parents[2] / "scripts" / "until_r2_check_noise.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    capsys.readouterr()
    script.main(str(final), draws=20)
    printed = capsys.readouterr().out
    report = json.loads(printed[printed.index("{"):].replace("NaN", "null"))
    logged = _lines(tmp_path / "r")[-1]["val_r2"]
    assert report["the_check"]["dx"] == pytest.approx(logged["dx"], abs=1e-4)
    assert report["the_check"]["dy"] == pytest.approx(logged["dy"], abs=1e-4)
    assert report["the_check"]["dz"] is None and logged["dz"] is None  # no spread: no R²
    assert report["check_transitions"] == min(64, report["val_transitions"])
    assert report["whole_split"]["dx"] != report["the_check"]["dx"] or (
        report["check_transitions"] == report["val_transitions"])
