"""Replays of stored episodes: fixture episodes restore their stored states exactly, the
policy's agreement with the stored actions is shown and never refuses, states that do not fit
the scene are refused by name, traces without states fall back to driving their actions with a
millimetre warning, overlays are switchable, MP4s are cached, the .rrd holds both runs.

Nothing here depends on one machine's rendering or rounding: a restored state is the stored
one, and the agreement is compared only with another measured on the same machine."""

from __future__ import annotations

import dataclasses
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from tap_core import checkpoint, workspace
from tap_core.data.trace import load_trace, save_trace
from tap_core.errors import DataError
from tap_core.evaluation.replay import cache
from tap_core.evaluation.replay.cache import replay_episode, replay_videos
from tap_core.evaluation.replay.checks import REFUSE_M, WARN_M
from tap_core.evaluation.replay.config import (
    NotReplayable,
    ReplayError,
    ReplayMismatch,
    check_size,
)
from tap_core.evaluation.replay.recording import recording_bytes
from tap_core.evaluation.replay.simulation import compose, with_states
from tap_core.evaluation.replay.source import replay_source, resolve_policy
from tap_core.sim.overlays import Overlays
from tap_core.sim.views import CAMERAS, CLOSEUP, POLICY_CAMERA
from tap_core.store import LabelStore, read_results
from tap_core.workspace import FIXTURES

CARROT, PUMPKIN = "put_carrot_on_plate", "push_pumpkin_left"


def assert_on_trace(replay, trace) -> None:
    """The restored end effector is where the trace has it, within one physics substep of
    motion: a trace reads positions after mj_step, which leaves them at the last substep's
    start, while a restored state shows its own. A substep moves the arm less than the whole
    control step does, so each step's displacement bounds the gap (plus 0.1 mm)."""
    gap = np.linalg.norm(replay.ee_pos - trace.ee_pos, axis=1)
    step = np.r_[0.0, np.linalg.norm(np.diff(trace.ee_pos, axis=0), axis=1)]
    assert np.all(gap <= step + 1e-4), (gap - step).max()
    assert replay.max_deviation < REFUSE_M



def first_failure(model: str, task: str, scenario: str | None = None) -> int:
    """Id of the fixtures' first stored failure of `model` on `task` that kept its video."""
    df = read_results(f"sqlite:///{FIXTURES / 'results.db'}")
    rows = df[(df["model"] == model) & (df["task"] == task) & ~df["success"].astype(bool)
              & df["video"].notna() & (df["scenario"] == scenario if scenario else True)]
    return int(rows["id"].min())


MATCHING = (first_failure("tap_stage2", CARROT, "background"),
            first_failure("tap_stage2", PUMPKIN), first_failure("standard_bc", CARROT))
FIRST = MATCHING[0]
MISFIT = first_failure("tap_stage2", CARROT, "standard")  # its states claim another model
SIZE = 192  # small enough to keep the tests quick; the page default (384) is checked in bench


def edit_trace(path: Path, **changes) -> None:
    """Rewrite a stored trace with some fields replaced."""
    save_trace(dataclasses.replace(load_trace(path), **changes), path)


def make_workspace(root: Path, ids=(*MATCHING, MISFIT)) -> tuple[Path, dict[int, dict]]:
    """A workspace with the fixtures' store, checkpoints and the traces of `ids`."""
    root.mkdir(parents=True)
    workspace.mark_seeded(root)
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
    if MISFIT in eps:  # what a trace recorded with another robot model would hold
        path = root / eps[MISFIT]["trace"]
        scene = load_trace(path).scene
        edit_trace(path, scene={**scene, "nbody": scene["nbody"] + 1,
                                "bodies": [*scene["bodies"], "extra_link"]})
    return root, eps


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    return make_workspace(tmp_path_factory.mktemp("replay") / "ws")


@pytest.fixture(scope="module")
def replays(ws):
    root, eps = ws
    return {i: replay_episode(eps[i], [root], SIZE) for i in MATCHING}


def test_fixture_episodes_restore_their_stored_states_exactly(ws, replays) -> None:
    root, eps = ws
    for i, replay in replays.items():
        trace = load_trace(root / eps[i]["trace"])
        assert replay.mode == "restored states"
        assert_on_trace(replay, trace)
        np.testing.assert_array_equal(replay.actions, trace.actions)
        assert set(replay.frames) == {POLICY_CAMERA, CLOSEUP}
        for frames in replay.frames.values():
            assert frames.shape == (trace.num_steps + 1, SIZE, SIZE, 3)
        assert replay.observations.shape == (trace.num_steps + 1, 128, 128, 3)
        assert replay.timings["render_s"] > 0 and replay.warnings == []


def test_the_policys_agreement_is_information_not_a_refusal(ws, replays, tmp_path) -> None:
    root, eps = ws
    today = replays[FIRST].agreement
    assert today is not None and np.isfinite(today)
    assert any("The policy today acts within" in n for n in replays[FIRST].notes)
    changed, _ = make_workspace(tmp_path / "ws", ids=(FIRST,))
    path = changed / eps[FIRST]["checkpoint"]
    policy = checkpoint.load(path)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p, generator=torch.Generator().manual_seed(0)))
    checkpoint.save(policy, path)
    cache.RECENT.clear()
    replay = replay_episode(eps[FIRST], [changed], SIZE)  # replays all the same
    assert replay.mode == "restored states" and replay.agreement > today
    np.testing.assert_array_equal(replay.frames[POLICY_CAMERA],
                                  replays[FIRST].frames[POLICY_CAMERA])


def test_states_that_do_not_fit_the_scene_are_refused_by_name(ws) -> None:
    root, eps = ws
    with pytest.raises(ReplayMismatch, match=r"do not fit the scene .*nbody .*bodies differ"):
        replay_episode(eps[MISFIT], [root], 128)


def test_a_trace_without_states_drives_its_actions_and_warns_in_millimetres(tmp_path) -> None:
    """The margins come from this machine's own drift: driving the stored actions here lands
    `drift` from the stored trace (a few mm on another CPU, or under TAP_PHYSICS_JITTER), and
    the replay warns or refuses exactly as that drift says. Errors of known size are then added
    to what this machine itself simulates: 4 mm warns at the step it starts, 5 cm refuses."""
    root, eps = make_workspace(tmp_path / "ws", ids=(FIRST,))
    path = root / eps[FIRST]["trace"]
    old = load_trace(path)
    edit_trace(path, states=None, scene=None)
    driven, drift, _, _ = with_states(replay_source(eps[FIRST], [root]))

    def replay():
        cache.RECENT.clear()
        return replay_episode(eps[FIRST], [root], 128, segmentation=False)

    if drift >= REFUSE_M:
        with pytest.raises(ReplayMismatch, match=r"refused from 10 mm"):
            replay()
    else:
        shown = replay()
        assert shown.mode == "stored actions" and shown.agreement is None
        np.testing.assert_array_equal(shown.actions, old.actions)
        assert shown.max_deviation == pytest.approx(drift, abs=1e-9)
        assert bool(shown.warnings) == (drift >= WARN_M), shown.warnings
    # the trace as this machine simulates it: no drift, then errors of known size
    edit_trace(path, states=None, scene=None, ee_pos=driven.ee_pos,
               object_pos=driven.object_pos)
    shown = replay()
    assert shown.max_deviation < 1e-9 and shown.warnings == []
    shifted = driven.ee_pos.copy()
    shifted[20:] += 0.004  # 4 mm: shown, with a warning that says how far and where
    edit_trace(path, states=None, scene=None, ee_pos=shifted)
    assert replay().warnings == ["this replay simulates the stored actions again and drifts "
                                 "from the recorded episode: the end effector is 4 mm off at "
                                 "step 20"]
    shifted[20:] += 0.05  # 5 cm more: refused, in millimetres, at the step it happens
    edit_trace(path, states=None, scene=None, ee_pos=shifted)
    with pytest.raises(ReplayMismatch, match=r"at step 20 the end effector is 54 mm from "
                                                r"the stored trace \(refused from 10 mm\)"):
        replay()


def test_older_traces_get_states_by_driving_their_actions_again(ws) -> None:
    root, eps = ws
    src = replay_source(eps[FIRST], [root])
    src = dataclasses.replace(src, trace=dataclasses.replace(src.trace, states=None, scene=None))
    trace, deviation, success, partial = with_states(src)
    assert trace.states.shape[0] == trace.num_steps + 1 == src.trace.num_steps + 1
    assert trace.scene["state_size"] == trace.states.shape[1]
    assert deviation < REFUSE_M
    assert (success, partial) == (bool(eps[FIRST]["success"]), bool(eps[FIRST]["partial"]))
    np.testing.assert_array_equal(trace.actions, src.trace.actions)


def test_what_cannot_be_replayed_says_why(ws, tmp_path) -> None:
    root, eps = ws
    imported = {**eps[FIRST], "source": "import", "uid": "x"}
    with pytest.raises(NotReplayable, match="native resolution"):
        replay_episode(imported, [root])
    with pytest.raises(NotReplayable, match="trace .* is missing"):
        replay_episode({**eps[FIRST], "uid": "y"}, [tmp_path])
    for bad in (100, 385, 1000, "big"):
        with pytest.raises(ReplayError, match=r"even number .*\[128, 768\]"):
            check_size(bad)


def test_a_missing_checkpoint_still_replays_without_the_agreement(ws) -> None:
    root, eps = ws
    episode = {**eps[FIRST], "uid": "gone", "checkpoint": "checkpoints/gone.safetensors"}
    replay = replay_episode(episode, [root], 128, segmentation=False)
    assert replay.mode == "restored states" and replay.agreement is None
    assert any("not measured" in n and "gone" in n for n in replay.notes)


def test_a_stored_callable_never_runs_without_the_opt_in(ws, tmp_path, monkeypatch) -> None:
    root, eps = ws
    marker = tmp_path / "pwned"
    monkeypatch.delenv("TAP_ALLOW_CODE", raising=False)
    episode = {**eps[FIRST], "uid": "evil", "checkpoint": f"callable:os:system@touch {marker}"}
    replay = replay_episode(episode, [root], 128, segmentation=False)
    assert not marker.exists() and replay.agreement is None
    assert any("TAP_ALLOW_CODE=1" in n for n in replay.notes)


def test_a_stored_path_outside_the_roots_is_not_followed(ws, tmp_path) -> None:
    root, eps = ws
    outside = tmp_path / "elsewhere"
    shutil.copytree(root / "checkpoints", outside)
    for ckpt in (str(outside / Path(eps[FIRST]["checkpoint"]).name),
                 "../" * 12 + str(outside / Path(eps[FIRST]["checkpoint"]).name)):
        with pytest.raises(NotReplayable, match="missing"):
            resolve_policy(ckpt, [root], "e")


def test_a_trace_whose_neighbours_link_out_is_not_read(tmp_path) -> None:
    """`videos/ep.mp4` lies in the workspace, but its .npz and .json are links elsewhere: the
    trace is refused, not plotted from outside."""
    root, eps = make_workspace(tmp_path / "ws", ids=(FIRST,))
    stored = root / eps[FIRST]["trace"]
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (root / "videos").mkdir(exist_ok=True)
    (root / "videos" / "ep.mp4").write_bytes(b"not a video")
    for suffix in (".npz", ".json"):
        shutil.move(stored.with_suffix(suffix), outside / f"ep{suffix}")
        (root / "videos" / f"ep{suffix}").symlink_to(outside / f"ep{suffix}")
    with pytest.raises(NotReplayable, match="links outside its folder"):
        replay_source({**eps[FIRST], "trace": "videos/ep.mp4"}, [root])
    with pytest.raises(DataError, match="links outside its folder"):
        load_trace(root / "videos" / "ep.mp4")
    assert load_trace(outside / "ep.npz").num_steps == eps[FIRST]["steps"]  # the file is fine


def test_overlays_switch_on_and_off(replays) -> None:
    replay = replays[FIRST]
    cam = POLICY_CAMERA
    plain = compose(replay, cam)
    np.testing.assert_array_equal(compose(replay, cam, Overlays()), replay.frames[cam])
    for name in ("arrow", "gripper", "outline", "onset"):
        drawn = compose(replay, cam, Overlays(**{name: True}), onset_frame=10)
        assert (drawn != plain).any(axis=-1).sum() > 20, name  # each overlay draws something
        np.testing.assert_array_equal(compose(replay, cam, Overlays(), onset_frame=10),
                                      plain)
    onset = compose(replay, cam, Overlays(onset=True), onset_frame=10)
    assert (onset[10, 0, SIZE // 2] != plain[10, 0, SIZE // 2]).any()  # border from the onset
    np.testing.assert_array_equal(onset[9, 0, SIZE // 2], plain[9, 0, SIZE // 2])  # not before


def test_videos_are_cached_in_the_workspace(ws, replays, monkeypatch, tmp_path) -> None:
    from tap_core.video import read_mp4

    root, eps = ws
    overlays = Overlays(arrow=True, gripper=True)
    paths = replay_videos(eps[FIRST], [root], SIZE, overlays, cache_dir=tmp_path)
    assert {p.name for p in paths.values()} == {
        f"{eps[FIRST]['uid']}-{c}-{SIZE}-arrow-gripper.mp4" for c in CAMERAS}
    frames = read_mp4(paths[CLOSEUP])
    assert frames.shape == (61, SIZE, SIZE, 3)
    cache.RECENT.clear()
    monkeypatch.setattr(cache, "simulate", lambda *a, **k: pytest.fail("simulated again"))
    assert replay_videos(eps[FIRST], [root], SIZE, overlays, cache_dir=tmp_path) == paths


def test_recording_holds_both_runs_on_one_timeline(replays, tmp_path) -> None:
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # rerun reports bad components as warnings
        data = recording_bytes([("TAP stage 2", replays[FIRST]),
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


def test_interactive_runs_replay_from_their_stored_states(tmp_path) -> None:
    from tap_core.evaluation.live import run_policies
    from tap_core.sim import Perturbation

    root = tmp_path / "ws"
    root.mkdir()
    workspace.mark_seeded(root)
    shutil.copytree(FIXTURES / "checkpoints", root / "checkpoints")
    url = f"sqlite:///{root / 'results.db'}"
    models = {"stage2": str(root / "checkpoints" / "stage2.safetensors")}
    runs = run_policies("push_pumpkin_left", 3, Perturbation(camera_azimuth=5.0), models,
                        store_url=url, attention_maps=False)
    store = LabelStore(url)
    episode = store.episode(runs[0].episode_id)
    store.close()
    replay = replay_episode(episode, [root], 128, segmentation=False)
    assert replay.mode == "restored states"
    assert_on_trace(replay, runs[0].rollout.trace)
    np.testing.assert_array_equal(replay.actions, runs[0].rollout.actions)
    # the restored frames show each state itself, not its last substep's start as the rollout
    # did (see assert_on_trace), so even here today's policy is a little off the stored actions
    assert replay.agreement is not None and replay.agreement < 0.05


def test_rollouts_of_spec_policies_replay_from_their_stored_states(tmp_path, monkeypatch) -> None:
    """A user's callable and a Qwen2.5-VL folder: `tap evaluate` stores their rollouts, and the
    replay restores their states; the callable's agreement is measured only with the opt-in."""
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
    monkeypatch.delenv("TAP_ALLOW_CODE", raising=False)
    for model, ep in episodes.items():
        replay = replay_episode(ep, [root], 128)
        assert replay.mode == "restored states", model
        assert_on_trace(replay, load_trace(root / ep["trace"]))
        assert replay.frames[POLICY_CAMERA].shape[1:] == (128, 128, 3)
        assert (replay.agreement is None) == (model == "user"), model
    cache.RECENT.clear()
    monkeypatch.setenv("TAP_ALLOW_CODE", "1")
    assert replay_episode(episodes["user"], [root], 128).agreement is not None
    assert resolve_policy(user, [root], "e") == user
    assert (resolve_policy("qwen_fast:models/tap-tiny?device=cpu", [tmp_path, root], "e")
            == f"qwen_fast:{folder}?device=cpu")
    with pytest.raises(NotReplayable, match="qwen_fast:gone"):
        resolve_policy("qwen_fast:gone", [root], "e")


def test_tap_traces_gives_an_older_trace_its_states(tmp_path, capsys, monkeypatch) -> None:
    from tap_core.cli import main

    root, eps = make_workspace(tmp_path / "ws", ids=(FIRST,))
    monkeypatch.setenv("TAP_WORKSPACE", str(root))  # the other episodes' traces are not here
    path = root / eps[FIRST]["trace"]
    edit_trace(path, states=None, scene=None)
    url = f"sqlite:///{root / 'results.db'}"
    assert main(["traces", "--store", url, "--dry-run"]) == 0
    assert "would add states to 1 traces" in capsys.readouterr().out
    assert load_trace(path).states is None  # a dry run writes nothing
    assert main(["traces", "--store", url]) == 0
    out = capsys.readouterr().out
    assert "added states to 1 traces" in out and "its trace" in out  # the rest: named, kept
    trace = load_trace(path)
    assert trace.states.shape[0] == trace.num_steps + 1 and trace.scene["nbody"] > 0
    cache.RECENT.clear()
    assert replay_episode(eps[FIRST], [root], 128, segmentation=False).mode == \
        "restored states"
    assert main(["traces", "--store", f"sqlite:///{FIXTURES / 'results.db'}"]) == 2
    assert "opens read-only" in capsys.readouterr().err


def test_tap_traces_reevaluates_an_episode_todays_physics_ends_otherwise(
        tmp_path, capsys, monkeypatch) -> None:
    """An episode whose stored outcome neither its actions nor its policy give today is named
    and kept; with --reevaluate its job runs again and the store holds the new recording, the
    old outcome under extras `rerecorded`. A labelled episode keeps its recording."""
    import sqlite3

    from tap_core.cli import main
    from tap_core.errors import LabelStoreError

    root, eps = make_workspace(tmp_path / "ws", ids=(FIRST,))
    monkeypatch.setenv("TAP_WORKSPACE", str(root))
    edit_trace(root / eps[FIRST]["trace"], states=None, scene=None)
    was = not eps[FIRST]["success"]  # a stored outcome today's physics cannot give
    with sqlite3.connect(root / "results.db") as conn:
        conn.execute("update episodes set success = ?, partial = ? where id = ?",
                     (was, was, FIRST))
    url = f"sqlite:///{root / 'results.db'}"
    assert main(["traces", "--store", url]) == 0
    out = capsys.readouterr().out
    assert "added states to 0 traces" in out and f"episode {FIRST}: driven again" in out
    assert main(["traces", "--store", url, "--reevaluate"]) == 0
    assert "1 evaluated again" in capsys.readouterr().out
    store = LabelStore(url)
    ep = store.episode(FIRST)
    assert ep["extras"]["rerecorded"]["was"] == {"success": was, "partial": was}
    assert (ep["uid"], ep["seed"], ep["model"]) == (eps[FIRST]["uid"], eps[FIRST]["seed"],
                                                    eps[FIRST]["model"])
    assert (ep["video"] is None) == bool(ep["success"]) == (ep["suggestion"] is None)
    store.add_label(FIRST, "ann", "execution", "slip")
    with pytest.raises(LabelStoreError, match="a person labelled its stored recording"):
        store.rerecord(FIRST, success=not ep["success"])
    assert store.episode(FIRST)["success"] == ep["success"]
    store.close()
    cache.RECENT.clear()
    replay = replay_episode(ep, [root], 128, segmentation=False)
    assert replay.mode == "restored states"
    assert_on_trace(replay, load_trace(root / ep["trace"]))
