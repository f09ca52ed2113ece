"""Replays of stored episodes: fixture episodes replay onto their traces, a changed checkpoint
is refused by name, overlays are switchable, MP4s are cached, the .rrd holds both runs."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from tap_core import checkpoint
from tap_core.data.trace import load_trace, save_trace
from tap_core.evaluation import replay as rp
from tap_core.sim.overlays import Overlays
from tap_core.store import LabelStore, read_results
from tap_core.workspace import FIXTURES

CARROT, PUMPKIN = "put_carrot_on_plate", "push_pumpkin_left"


def first_failure(model: str, task: str, scenario: str | None = None) -> int:
    """Id of the fixtures' first stored failure of `model` on `task` that kept its video."""
    df = read_results(f"sqlite:///{FIXTURES / 'results.db'}")
    rows = df[(df["model"] == model) & (df["task"] == task) & ~df["success"].astype(bool)
              & df["video"].notna() & (df["scenario"] == scenario if scenario else True)]
    return int(rows["id"].min())


# fixture failures: their traces carry the actions, so replays drive them and stay on the trace
MATCHING = (first_failure("tap_stage2", CARROT, "background"),
            first_failure("tap_stage2", PUMPKIN), first_failure("standard_bc", CARROT))
FIRST = MATCHING[0]
DIVERGING = first_failure("tap_stage2", CARROT, "standard")  # its trace moved (see below)
DIVERGE_AT, DIVERGE_M = 20, 0.005
SIZE = 192  # small enough to keep the tests quick; the page default (384) is checked in bench


def make_workspace(root: Path, ids=(*MATCHING, DIVERGING)) -> tuple[Path, dict[int, dict]]:
    """A workspace with the fixtures' store, checkpoints and the traces of `ids`."""
    root.mkdir(parents=True)
    (root / ".seeded").write_text("test\n")
    shutil.copy2(FIXTURES / "results.db", root / "results.db")
    shutil.copytree(FIXTURES / "checkpoints", root / "checkpoints")
    store = LabelStore(f"sqlite:///{root / 'results.db'}")
    eps = {i: store.episode(i) for i in ids}
    store.close()
    for ep in eps.values():
        for suffix in (".npz", ".json"):
            rel = Path(ep["trace"]).with_suffix(suffix)
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(FIXTURES / rel, root / rel)
    if DIVERGING in eps:  # what a changed physics would give: the trace and the sim part ways
        trace = load_trace(root / eps[DIVERGING]["trace"])
        trace.ee_pos[DIVERGE_AT:] += DIVERGE_M
        save_trace(trace, root / eps[DIVERGING]["trace"])
    return root, eps


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    return make_workspace(tmp_path_factory.mktemp("replay") / "ws")


@pytest.fixture(scope="module")
def replays(ws):
    root, eps = ws
    return {i: rp.replay_episode(eps[i], [root], SIZE) for i in MATCHING}


def test_fixture_episodes_replay_onto_their_traces(ws, replays) -> None:
    root, eps = ws
    for i, replay in replays.items():
        trace = load_trace(root / eps[i]["trace"])
        assert replay.mode == "stored actions" and replay.max_deviation < rp.TOLERANCE_M
        np.testing.assert_allclose(replay.ee_pos, trace.ee_pos, atol=rp.TOLERANCE_M)
        target = trace.objects("target")[0]
        np.testing.assert_allclose(replay.objects[target].pos[:, :2],
                                   trace.object_pos[target][:, :2], atol=0.05)
        assert set(replay.frames) == {rp.POLICY_CAMERA, rp.CLOSEUP}
        for frames in replay.frames.values():
            assert frames.shape == (trace.num_steps + 1, SIZE, SIZE, 3)
        np.testing.assert_allclose(replay.actions[:, 6], trace.gripper_cmd, atol=1e-4)


def test_a_diverging_replay_is_refused_with_the_step(ws) -> None:
    root, eps = ws
    with pytest.raises(rp.ReplayMismatch,
                       match=rf"at step {DIVERGE_AT} the end effector is 5 mm from the stored"):
        rp.replay_episode(eps[DIVERGING], [root], 128)


def test_a_changed_checkpoint_raises_the_mismatch(tmp_path) -> None:
    root, eps = make_workspace(tmp_path / "ws", ids=(FIRST,))
    path = root / eps[FIRST]["checkpoint"]
    policy = checkpoint.load(path)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    checkpoint.save(policy, path)
    with pytest.raises(rp.ReplayMismatch, match="the checkpoint changed"):
        rp.replay_episode(eps[FIRST], [root], 128)


def test_what_cannot_be_replayed_says_why(ws, tmp_path) -> None:
    root, eps = ws
    imported = {**eps[FIRST], "source": "import", "uid": "x"}
    with pytest.raises(rp.NotReplayable, match="native resolution"):
        rp.replay_episode(imported, [root])
    with pytest.raises(rp.NotReplayable, match="checkpoint .* is missing"):
        rp.replay_episode({**eps[FIRST], "uid": "y"}, [tmp_path])
    for bad in (100, 385, 1000, "big"):
        with pytest.raises(rp.ReplayError, match=r"even number .*\[128, 768\]"):
            rp.check_size(bad)


def test_overlays_switch_on_and_off(replays) -> None:
    replay = replays[FIRST]
    cam = rp.POLICY_CAMERA
    plain = rp.compose(replay, cam)
    np.testing.assert_array_equal(rp.compose(replay, cam, Overlays()), replay.frames[cam])
    for name in ("arrow", "gripper", "outline", "onset"):
        drawn = rp.compose(replay, cam, Overlays(**{name: True}), onset_frame=10)
        assert (drawn != plain).any(axis=-1).sum() > 20, name  # each overlay draws something
        np.testing.assert_array_equal(rp.compose(replay, cam, Overlays(), onset_frame=10),
                                      plain)
    onset = rp.compose(replay, cam, Overlays(onset=True), onset_frame=10)
    assert (onset[10, 0, SIZE // 2] != plain[10, 0, SIZE // 2]).any()  # border from the onset
    np.testing.assert_array_equal(onset[9, 0, SIZE // 2], plain[9, 0, SIZE // 2])  # not before


def test_videos_are_cached_in_the_workspace(ws, replays, monkeypatch, tmp_path) -> None:
    from tap_core.video import read_mp4

    root, eps = ws
    overlays = Overlays(arrow=True, gripper=True)
    paths = rp.replay_videos(eps[FIRST], [root], SIZE, overlays, cache_dir=tmp_path)
    assert {p.name for p in paths.values()} == {
        f"{eps[FIRST]['uid']}-{c}-{SIZE}-arrow-gripper.mp4" for c in rp.CAMERAS}
    frames = read_mp4(paths[rp.CLOSEUP])
    assert frames.shape == (61, SIZE, SIZE, 3)
    rp._RECENT.clear()
    monkeypatch.setattr(rp, "simulate", lambda *a, **k: pytest.fail("simulated again"))
    assert rp.replay_videos(eps[FIRST], [root], SIZE, overlays, cache_dir=tmp_path) == paths


def test_recording_holds_both_runs_on_one_timeline(replays, tmp_path) -> None:
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # rerun reports bad components as warnings
        data = rp.recording_bytes([("TAP stage 2", replays[FIRST]),
                                   ("Standard BC", replays[MATCHING[2]])])
    path = tmp_path / "run.rrd"
    path.write_bytes(data)
    assert path.stat().st_size > 10_000
    chunks = list(RrdReader(path).stream())
    entities = {c.entity_path for c in chunks}
    for slug in ("tap_stage_2", "standard_bc"):
        assert {f"/world/{slug}/objects", f"/world/{slug}/ee_path", f"/world/{slug}/ee",
                f"/world/{slug}/closeup/image", f"/world/{slug}/third_person/image"} <= entities
    assert any("step" in c.timeline_names for c in chunks if "objects" in c.entity_path)


def test_interactive_runs_replay_from_their_stored_actions(tmp_path) -> None:
    from tap_core.evaluation.live import run_policies
    from tap_core.sim import Perturbation

    root = tmp_path / "ws"
    root.mkdir()
    (root / ".seeded").write_text("test\n")
    shutil.copytree(FIXTURES / "checkpoints", root / "checkpoints")
    url = f"sqlite:///{root / 'results.db'}"
    models = {"stage2": str(root / "checkpoints" / "stage2.safetensors")}
    runs = run_policies("push_pumpkin_left", 3, Perturbation(camera_azimuth=5.0), models,
                        store_url=url, attention_maps=False)
    store = LabelStore(url)
    episode = store.episode(runs[0].episode_id)
    store.close()
    replay = rp.replay_episode(episode, [root], 128, segmentation=False)
    assert replay.mode == "stored actions" and replay.max_deviation == 0.0
    np.testing.assert_array_equal(replay.actions, runs[0].rollout.actions)
    policy = checkpoint.load(models["stage2"])
    with torch.no_grad():
        next(iter(policy.parameters())).mul_(1.5)
    checkpoint.save(policy, models["stage2"])
    rp._RECENT.clear()
    with pytest.raises(rp.ReplayMismatch, match="the checkpoint changed"):
        rp.replay_episode(episode, [root], 128, segmentation=False)


def test_rollouts_of_spec_policies_replay_from_their_stored_actions(tmp_path, monkeypatch) -> None:
    """A user's callable and a Qwen2.5-VL folder: `tap evaluate` stores their rollouts, and the
    replay resolves the spec (a folder path inside the workspace, a module name as it is),
    re-acts with the policy on every frame and stays on the trace."""
    from tap_core.evaluation.protocol import EvalConfig
    from tap_core.evaluation.runner import evaluate
    from tap_core.policies.tiny import write_tiny_qwen

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    root = tmp_path / "ws"
    folder = write_tiny_qwen(root / "models" / "tap-tiny")
    url = f"sqlite:///{root / 'results.db'}"
    user = "callable:tests.evaluation.user_policy:load@0.01"
    evaluate(EvalConfig(models={"user": user, "vla": f"qwen_fast:{folder}"},
                        tasks=["push_pumpkin_left"], trials=1, workers=1, store_url=url,
                        keep_videos="none"))
    store = LabelStore(url)
    episodes = {r.model: store.episode(int(r.id)) for r in store.results().itertuples()}
    store.close()
    for model, ep in episodes.items():
        replay = rp.replay_episode(ep, [root], 128)
        assert replay.mode == "stored actions", model
        assert replay.max_deviation < rp.TOLERANCE_M
        assert replay.frames[rp.POLICY_CAMERA].shape[1:] == (128, 128, 3)
    assert rp.resolve_policy(user, [root], "e") == user
    assert (rp.resolve_policy("qwen_fast:models/tap-tiny?device=cpu", [tmp_path, root], "e")
            == f"qwen_fast:{folder}?device=cpu")
    with pytest.raises(rp.NotReplayable, match="qwen_fast:gone"):
        rp.resolve_policy("qwen_fast:gone", [root], "e")
