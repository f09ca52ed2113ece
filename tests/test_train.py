import json
import os
import subprocess
import sys
import threading

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import tap_core.train as train_mod
from tap_core import checkpoint
from tap_core.cli import main
from tap_core.data.batches import (
    Prefetcher,
    _shift,
    augment,
    augment_batch,
    batch_indices,
    get_batch,
)
from tap_core.data.datasets import InverseDynamicsDataset
from tap_core.errors import ConfigError, DataError
from tap_core.model import PatchEmbed
from tap_core.parallel import torch_threads
from tap_core.resume import resumed_step
from tap_core.seeding import torch_step_seed
from tap_core.train import TrainConfig, lr_at, run_training
from tests.conftest import SMALL_MODEL


def _cfg(data, out, **kw):
    base = dict(stage="inverse_dynamics", data=[str(data)], out=str(out), steps=40,
                batch_size=32, lr=3e-3, eval_every=20, model=SMALL_MODEL, seed=0,
                augment=False)  # 32 px toy frames: a 4 px shift would hide the motion
    base.update(kw)
    return TrainConfig(**base)


def _metrics(out):
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_stage1_learns_the_square_motion(square_data, tmp_path):
    cfg = _cfg(square_data, tmp_path / "s1", steps=800, eval_every=200, lr=2e-3, val_samples=64)
    policy, final = run_training(cfg, progress=False)
    lines = _metrics(tmp_path / "s1")
    assert [x["step"] for x in lines] == [200, 400, 600, 800]
    first_loss = lines[0]["loss"]
    assert lines[-1]["loss"] < first_loss / 10, lines
    # predictions track the true action on held-in data
    ds = InverseDynamicsDataset(square_data)
    obs, nxt, act = get_batch(ds, np.arange(0, len(ds), 3), "inverse_dynamics")
    pred = checkpoint.load(final).predict(obs, next_obs=nxt)
    for d in (0, 1):
        assert np.corrcoef(pred[:, d].detach(), act[:, d])[0, 1] > 0.8


def test_stage2_from_stage1_and_bc(square_data, tmp_path):
    s1 = run_training(_cfg(square_data, tmp_path / "s1", steps=20), progress=False)[1]
    s2_policy, s2 = run_training(_cfg(square_data, tmp_path / "s2", stage="behavior_cloning",
                                      init_from=str(s1), steps=20), progress=False)
    meta = checkpoint.read_sidecar(s2)
    assert meta["stage"] == "behavior_cloning"
    assert "square" in meta["vocab"] and meta["provenance"]["train_config"]["init_from"] == str(s1)
    assert meta["provenance"]["data"]["skipped"]
    out = s2_policy.predict(torch.rand(2, 3, 32, 32), instruction=["move the square"] * 2)
    assert out.shape == (2, 7)
    bc = run_training(_cfg(square_data, tmp_path / "bc", stage="behavior_cloning", steps=20),
                      progress=False)[1]
    assert checkpoint.read_sidecar(bc)["provenance"]["train_config"]["init_from"] is None


def test_resume_reproduces_uninterrupted_run(square_data, tmp_path):
    full = _cfg(square_data, tmp_path / "full", steps=40, eval_every=20)
    run_training(full, progress=False)
    _interrupt_at(_cfg(square_data, tmp_path / "part", steps=40, eval_every=20), step=20)
    resumed = _cfg(square_data, tmp_path / "part", steps=40, eval_every=20, resume=True)
    run_training(resumed, progress=False)
    a, b = _metrics(tmp_path / "full"), _metrics(tmp_path / "part")
    assert [x["step"] for x in b] == [20, 40]
    for x, y in zip(a, b, strict=True):
        assert x["loss"] == pytest.approx(y["loss"], rel=1e-5)
        assert x["val_loss"] == pytest.approx(y["val_loss"], rel=1e-5)
    wa = load_file(str(tmp_path / "full" / "final.safetensors"))
    wb = load_file(str(tmp_path / "part" / "final.safetensors"))
    assert all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)


def test_a_run_stopped_between_resume_state_and_checkpoint_resumes_from_its_last_checkpoint(
        square_data, tmp_path, monkeypatch):
    """Killed after step 20's metrics line and resume state, before its checkpoint: the resume
    continues from 20, writes the missing checkpoint of 20 and one metrics line per step."""
    cfg = _cfg(square_data, tmp_path / "part", steps=40, eval_every=20)
    original = train_mod.save_step_checkpoint

    class Killed(Exception):
        pass

    def killed_at_20(session, step):
        if step == 20:
            raise Killed
        original(session, step)

    monkeypatch.setattr(train_mod, "save_step_checkpoint", killed_at_20)
    with pytest.raises(Killed):
        run_training(cfg, progress=False)
    out = tmp_path / "part"
    assert resumed_step(out) == 20 and not list(out.glob("step-*"))
    monkeypatch.setattr(train_mod, "save_step_checkpoint", original)
    session = train_mod.setup(_cfg(square_data, out, steps=40, eval_every=20, resume=True))
    assert session.start == 20
    assert checkpoint.read_sidecar(out / "step-00000020")["provenance"]["step"] == 20
    saved = load_file(str(out / "step-00000020.safetensors"))
    assert all(torch.equal(v, session.policy.state_dict()[k]) for k, v in saved.items())


def test_a_resume_drops_metrics_lines_its_state_does_not_hold(square_data, tmp_path):
    """A metrics line written after the last resume state (the run died before saving it) is
    dropped on resume, so the resumed run's lines are each step's once."""
    out = tmp_path / "part"
    _interrupt_at(_cfg(square_data, out, steps=40, eval_every=20), step=20)
    with open(out / "metrics.jsonl", "a") as f:  # a line of step 40 whose state never landed
        f.write(json.dumps({"step": 40, "loss": 9.9}) + "\n")
    run_training(_cfg(square_data, out, steps=40, eval_every=20, resume=True), progress=False)
    lines = _metrics(out)
    assert [x["step"] for x in lines] == [20, 40] and lines[-1]["loss"] != 9.9


def _interrupt_at(cfg, step):
    """Run cfg but stop (as if killed) right after the checkpoint at `step`."""
    original = train_mod._log_and_save

    class Stop(Exception):
        pass

    def save_then_stop(session, done, *rest):
        original(session, done, *rest)
        if done == step:
            raise Stop

    train_mod._log_and_save = save_then_stop
    try:
        with pytest.raises(Stop):
            run_training(cfg, progress=False)
    finally:
        train_mod._log_and_save = original


def test_learning_rate_warms_up_linearly_then_decays_by_cosine():
    cfg = TrainConfig(data=["x"], steps=100, lr=1.0, warmup_ratio=0.05)
    assert lr_at(cfg, 0) == pytest.approx(0.2) and lr_at(cfg, 4) == pytest.approx(1.0)
    assert lr_at(cfg, 99) < 0.01 and lr_at(cfg, 50) < lr_at(cfg, 10)


@pytest.mark.parametrize("kw,match", [({"stage": "rl"}, "stage"), ({"steps": 0}, "steps"),
                                      ({"lr": -1}, "lr"), ({"data": []}, "data"),
                                      ({"freeze_encoder": True, "stage": "behavior_cloning"},
                                       "Stage 1")])
def test_train_config_validation(kw, match):
    base = {"data": ["x"], **kw}
    with pytest.raises(ConfigError, match=match):
        TrainConfig(**base)


def test_freeze_encoder_keeps_phi(square_data, tmp_path):
    init = run_training(_cfg(square_data, tmp_path / "a", steps=2), progress=False)[1]
    before = checkpoint.load(init).phi.state_dict()
    policy, _ = run_training(_cfg(square_data, tmp_path / "b", steps=5, init_from=str(init),
                                  freeze_encoder=True), progress=False)
    assert all(torch.equal(v, policy.phi.state_dict()[k]) for k, v in before.items())


def test_cli_train_and_errors(square_data, tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["train", "--stage", "inverse_dynamics", "--data", str(square_data), "--steps",
               "4", "--eval-every", "2", "--out", str(out), "--model-config",
               json.dumps(SMALL_MODEL)])
    assert rc == 0 and (out / "final.safetensors").is_file()
    assert sorted(p.name for p in out.glob("step-*.safetensors")) == [
        "step-00000002.safetensors", "step-00000004.safetensors"]
    rc = main(["train", "--stage", "behavior_cloning", "--data", str(tmp_path / "none"),
               "--steps", "4", "--out", str(tmp_path / "x")])
    assert rc == 2 and "does not exist" in capsys.readouterr().err


DIST_SCRIPT = """
import sys, json
from safetensors.torch import save_file
from accelerate import PartialState
from tap_core.train import TrainConfig, run_training
cfg = TrainConfig(**json.loads(sys.argv[1]))
policy, _ = run_training(cfg, progress=False)
rank = PartialState().process_index
save_file({k: v.contiguous() for k, v in policy.state_dict().items()}, f"{cfg.out}/rank{rank}.st")
"""


@pytest.mark.slow
def test_two_process_training_ends_identical(square_data, tmp_path):
    script = tmp_path / "dist.py"
    script.write_text(DIST_SCRIPT)
    cfg = dict(stage="inverse_dynamics", data=[str(square_data)], out=str(tmp_path / "d"),
               steps=6, batch_size=8, eval_every=3, model=SMALL_MODEL)
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
         "--master_port", "29533", str(script), json.dumps(cfg)],
        capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    w0 = load_file(str(tmp_path / "d" / "rank0.st"))
    w1 = load_file(str(tmp_path / "d" / "rank1.st"))
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    meta = checkpoint.read_sidecar(tmp_path / "d" / "final.safetensors")
    assert meta["provenance"]["world_size"] == 2
    init = TrainConfig(**{**cfg, "out": str(tmp_path / "single")})
    single, _ = run_training(init, progress=False)
    assert not all(torch.equal(single.state_dict()[k], w0[k]) for k in w0)  # 2 ranks saw more data


def test_augmentation_is_seeded_and_in_range():
    frames = torch.rand(4, 3, 32, 32)
    a = augment(frames, torch.Generator().manual_seed(0))
    b = augment(frames, torch.Generator().manual_seed(0))
    c = augment(frames, torch.Generator().manual_seed(1))
    assert a.shape == frames.shape and torch.equal(a, b) and not torch.equal(a, c)
    assert a.min() >= 0 and a.max() <= 1 and not torch.equal(a, frames)


def test_augmentation_is_a_replicate_padded_crop_and_jitter():
    """The gathered shift is the replicate-pad-then-crop it replaces, for both layouts."""
    frames = torch.rand(3, 3, 16, 20)
    for layout in (torch.contiguous_format, torch.channels_last):
        gen = torch.Generator().manual_seed(5)
        got = augment(frames.contiguous(memory_format=layout), gen, pad=3)
        gen = torch.Generator().manual_seed(5)
        dx, dy = (torch.randint(0, 7, (3,), generator=gen) for _ in range(2))
        brightness, contrast = (1 + 0.2 * (torch.rand(3, 1, 1, 1, generator=gen) - 0.5)
                                for _ in range(2))
        padded = torch.nn.functional.pad(frames, (3,) * 4, mode="replicate")
        crop = torch.stack([padded[i, :, dy[i]:dy[i] + 16, dx[i]:dx[i] + 20] for i in range(3)])
        mean = crop.mean(dim=(1, 2, 3), keepdim=True)
        want = ((crop - mean) * contrast + mean * brightness).clamp(0, 1)
        torch.testing.assert_close(got, want)


def test_the_shift_is_the_replicate_padded_crop_exactly_on_stored_frames():
    """On uint8 frames as stored (what training shifts), every shift up to the pad, odd
    sizes: the crop of the replicate-padded frame, value for value; and augmenting the stored
    frames gives the floats of augmenting them scaled first, bit for bit."""
    frames = torch.randint(0, 256, (2, 11, 13, 3), dtype=torch.uint8)  # (B, H, W, C)
    padded = torch.nn.functional.pad(frames.permute(0, 3, 1, 2).float(), (4,) * 4,
                                     mode="replicate")
    for dy in range(-4, 5):
        for dx in range(-4, 5):
            out = np.empty((11, 13, 3), np.uint8)
            _shift(out, frames[1].numpy(), dy, dx)
            want = padded[1, :, 4 + dy:4 + dy + 11, 4 + dx:4 + dx + 13].permute(1, 2, 0)
            assert torch.equal(torch.from_numpy(out).float(), want), (dy, dx)
    stored = frames.permute(0, 3, 1, 2)  # channels-last, as batches are
    scaled = stored.float().div_(255.0)
    got = augment(stored, torch.Generator().manual_seed(3))
    assert torch.equal(got, augment(scaled, torch.Generator().manual_seed(3)))
    assert got.dtype == torch.float32 and not torch.equal(got, scaled)


def test_stage1_pairs_share_one_augmentation():
    frames = torch.rand(4, 3, 32, 32)
    obs, goal = augment_batch(frames, frames.clone(), "inverse_dynamics",
                              torch.Generator().manual_seed(0))
    assert torch.equal(obs, goal) and not torch.equal(obs, frames)  # no fake motion
    obs, words = augment_batch(frames, ["pick"] * 4, "behavior_cloning",
                               torch.Generator().manual_seed(0))
    assert obs.shape == frames.shape and words == ["pick"] * 4


def test_augmented_training_sees_other_inputs_than_plain_training(square_data, tmp_path):
    """The same seed and steps with and without augmentation: the sidecar says which, and the
    weights differ, since augmentation changed what the steps saw (an `augment` flag that did
    nothing would leave them equal)."""
    weights = {}
    for augmented in (True, False):
        _, final = run_training(_cfg(square_data, tmp_path / f"aug{augmented}", steps=4,
                                     eval_every=2, augment=augmented), progress=False)
        conf = checkpoint.read_sidecar(final)["provenance"]["train_config"]
        assert conf["augment"] is augmented
        weights[augmented] = checkpoint.load(final).state_dict()
    assert any(not torch.equal(weights[True][k], weights[False][k]) for k in weights[True])


def test_a_training_step_feeds_the_loss_the_augmented_batch(square_data, tmp_path, monkeypatch):
    """What train_step hands the loss: with augment, the step's frames shifted and jittered by
    the step's own generator (both frames of a pair alike); without it, the frames as stored.
    And an augmented run still learns: its loss falls."""
    seen = []
    real = train_mod.compute_loss

    def spy(model, obs, goal, actions, stage):
        seen.append((obs.clone(), goal.clone()))
        return real(model, obs, goal, actions, stage)

    monkeypatch.setattr(train_mod, "compute_loss", spy)
    for augmented in (False, True):
        cfg = _cfg(square_data, tmp_path / f"s{augmented}", augment=augmented)
        s = train_mod.setup(cfg)
        seen.clear()
        train_mod.train_step(s, 3)
        idx = batch_indices(cfg.seed, 3, 0, len(s.train_ds), cfg.batch_size)
        obs, goal, _ = get_batch(s.train_ds, idx, cfg.stage)
        got_obs, got_goal = seen[0]
        if not augmented:
            assert torch.equal(got_obs, obs) and torch.equal(got_goal, goal)
            continue
        gen = torch.Generator().manual_seed(torch_step_seed(cfg.seed, 3, 0))
        want_obs, want_goal = augment_batch(obs, goal, cfg.stage, gen)
        assert torch.equal(got_obs, want_obs) and torch.equal(got_goal, want_goal)
        assert not torch.equal(got_obs, obs) and got_obs.min() >= 0 and got_obs.max() <= 1
    monkeypatch.setattr(train_mod, "compute_loss", real)
    out = tmp_path / "learns"
    run_training(_cfg(square_data, out, steps=60, augment=True), progress=False)
    lines = _metrics(out)
    assert lines[-1]["loss"] < lines[0]["loss"], lines


def _prefetch_threads():
    return [t for t in threading.enumerate() if t.name == "tap-prefetch"]


def _recorded_run(cfg, monkeypatch):
    """(the loss of every step, the final weights) of a run of cfg; every step checks that
    batches are prepared ahead exactly when cfg.prefetch says (a core is left for it here)."""
    losses, ahead, real = [], [], train_mod.train_step
    monkeypatch.setattr(train_mod, "available_cores", lambda: torch.get_num_threads() + 1)

    def record(*args):
        ahead.append(bool(_prefetch_threads()))
        losses.append(real(*args))
        return losses[-1]

    monkeypatch.setattr(train_mod, "train_step", record)
    policy, _ = run_training(cfg, progress=False)
    monkeypatch.setattr(train_mod, "train_step", real)
    assert any(ahead) is cfg.prefetch
    return losses, policy.state_dict()


@pytest.mark.parametrize("stage", ["inverse_dynamics", "behavior_cloning"])
def test_prefetching_trains_bit_for_bit_as_preparing_each_batch_in_turn(
        square_data, tmp_path, monkeypatch, stage):
    """30 augmented steps with dropout (the global torch RNG, reseeded each step) with batches
    prepared ahead on the background thread and without: the same loss at every step and the
    same final weights, exactly. A producer that drew from a generator the step also draws
    from, or prepared another step's batch, would change both."""
    runs = {}
    for prefetch in (False, True):
        cfg = _cfg(square_data, tmp_path / f"p{prefetch}", stage=stage, steps=30, eval_every=10,
                   augment=True, prefetch=prefetch, model={**SMALL_MODEL, "dropout": 0.1})
        runs[prefetch] = _recorded_run(cfg, monkeypatch)
    (loss_off, w_off), (loss_on, w_on) = runs[False], runs[True]
    assert len(loss_on) == 30 and loss_on == loss_off
    assert all(torch.equal(w_off[k], w_on[k]) for k in w_off)
    assert not _prefetch_threads()


def test_a_batch_error_reaches_the_trainer_as_itself(square_data, tmp_path, monkeypatch):
    """An exception while preparing a batch on the background thread is raised by
    run_training (the same object, after the steps before it ran), and no thread is left."""
    err, real, prepared = DataError("chunk 3 does not decode"), train_mod.step_batch, []

    def failing(s, step):
        if step == 7:
            raise err
        prepared.append(step)
        return real(s, step)

    monkeypatch.setattr(train_mod, "step_batch", failing)
    monkeypatch.setattr(train_mod, "available_cores", lambda: torch.get_num_threads() + 1)
    with pytest.raises(DataError) as raised:
        run_training(_cfg(square_data, tmp_path / "err", steps=20, prefetch=True),
                     progress=False)
    assert raised.value is err and prepared == list(range(7))
    assert not _prefetch_threads()


def test_batches_are_prepared_ahead_only_where_a_core_is_left_for_the_thread(
        monkeypatch, square_data, tmp_path):
    """With as many torch threads as cores, a prefetching thread takes a core from OpenMP's
    team, so the trainer prepares batches in turn; with a core to spare it prepares ahead;
    `prefetch=False` always prepares in turn."""
    on, off = (_cfg(square_data, tmp_path, prefetch=p) for p in (True, False))
    with torch_threads(2):
        for n_cores, want in ((2, False), (3, True), (8, True)):
            monkeypatch.setattr(train_mod, "available_cores", lambda n=n_cores: n)
            assert train_mod.prefetches(on) is want and train_mod.prefetches(off) is False
    with torch_threads(1):
        monkeypatch.setattr(train_mod, "available_cores", lambda: 2)  # two one-thread trainers, as the
        assert train_mod.prefetches(on) is True  # experiment trains its policies
    assert 1 <= train_mod.available_cores() <= (os.cpu_count() or 1)


def test_prefetcher_yields_in_order_and_stops_its_thread():
    with Prefetcher(lambda i: i * i, range(10), depth=2) as squares:
        assert list(squares) == [i * i for i in range(10)]
    assert list(Prefetcher(lambda i: i + 1, range(3), depth=0)) == [1, 2, 3]
    with Prefetcher(lambda i: i, range(10**6), depth=2) as items:  # left early
        assert next(items) == 0 and next(items) == 1
    assert not _prefetch_threads()

    class Boom(Exception):
        pass

    def produce(i):
        if i == 2:
            raise Boom(i)
        return i

    with Prefetcher(produce, range(5), depth=1) as items:
        assert [next(items), next(items)] == [0, 1]
        with pytest.raises(Boom):
            next(items)
    assert not _prefetch_threads()


def test_channels_last_phi_trains_as_the_contiguous_layout_did_within_seed_noise(
        square_data, tmp_path, monkeypatch):
    """phi's maps are channels-last (its weights and PatchEmbed's output): the same math as the
    contiguous layout it replaced, rounded differently. Over 500 Stage 1 steps its losses stay
    closer to the contiguous run's of the same seed than another seed's run is."""
    def losses(name, seed):
        run_training(_cfg(square_data, tmp_path / name, steps=500, eval_every=100,
                          batch_size=16, seed=seed), progress=False)
        return np.array([line["loss"] for line in _metrics(tmp_path / name)])

    channels_last, other_seed = losses("cl", 0), losses("cl-seed1", 1)
    fresh, embed = train_mod.initial_policy, PatchEmbed.forward  # the layout before
    monkeypatch.setattr(train_mod, "initial_policy", lambda cfg, seed: fresh(cfg, seed).to(
        memory_format=torch.contiguous_format))
    monkeypatch.setattr(PatchEmbed, "forward",
                        lambda self, images: embed(self, images).contiguous())
    contiguous = losses("contiguous", 0)
    policy = checkpoint.load(tmp_path / "cl" / "final")
    assert policy.phi.feature_layer.weight.is_contiguous(memory_format=torch.channels_last)
    assert np.abs(channels_last - contiguous).max() < 0.5 * np.abs(channels_last - other_seed).max()
    assert not np.array_equal(channels_last, contiguous)  # the layouts did differ
