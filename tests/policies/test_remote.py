"""Policies over the openpi websocket protocol: the wire format, `tap serve`, `remote:` specs,
their chunk rules, their bounds against a bad server, and who a page may connect to."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from websockets.sync.server import serve

from tap_core.attention.gradcam import AttentionConfig
from tap_core.attention.gradcam import gradcam as attention_gradcam
from tap_core.checkpoint import load
from tap_core.errors import ConfigError
from tap_core.policies import NativePolicy, PolicyRef, load_policy
from tap_core.policies.attribution import gradcam
from tap_core.policies.remote import ChunkedActor, RemoteError, RemotePolicy
from tap_core.policies.serve import PolicyServer, serving
from tap_core.policies.wire import WireError, packb, unpackb
from tap_core.sim.env import Observation

ROOT = Path(__file__).resolve().parents[2]
CKPT = ROOT / "fixtures" / "checkpoints"
TEXT = "put the carrot on the plate"


def frames(n: int = 3, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 128, 128, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def stage2():
    return NativePolicy(load(CKPT / "stage2.safetensors"))


@pytest.fixture(scope="module")
def served(stage2):
    with serving(stage2) as url:
        yield url


class Scripted:
    """A hand-written openpi server: `answer(obs, n) -> bytes | str | None` per request (None:
    no reply), after the metadata `meta` (bytes sent as they are)."""

    def __init__(self, answer, meta=None):
        self.answer, self.meta, self.n = answer, meta if meta is not None else {}, 0
        self.seen: list[dict] = []

    def handle(self, ws):
        ws.send(self.meta if isinstance(self.meta, bytes) else packb(self.meta))
        for message in ws:
            obs = unpackb(message)
            self.seen.append(obs)
            out = self.answer(obs, self.n)
            self.n += 1
            if out is None:
                time.sleep(5)
                continue
            ws.send(out)

    def __enter__(self) -> str:
        self.server = serve(self.handle, "127.0.0.1", 0, compression=None)
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        return f"ws://127.0.0.1:{self.server.socket.getsockname()[1]}"

    def __exit__(self, *exc):
        self.server.shutdown()


def chunk_server(horizon: int = 4):
    """Replies with a chunk whose action k of query n is [n, k, 0, ..., 0] (8 numbers)."""
    def answer(obs, n):
        chunk = np.zeros((horizon, 8), np.float32)
        chunk[:, 0], chunk[:, 1] = n, np.arange(horizon)
        return packb({"actions": chunk})
    return Scripted(answer, meta={"policy": "chunky"})


def obs(seed: int = 0) -> Observation:
    return Observation(frames(1, seed)[0], None, np.arange(13, dtype=np.float64))


# ----------------------------------------------------------------------------- the wire
def test_the_wire_writes_arrays_as_openpi_does_and_reads_them_back():
    a = np.arange(12, dtype="<f4").reshape(3, 4)
    openpi_bytes = msgpack.packb({"actions": {b"__ndarray__": True, b"data": a.tobytes(),
                                              b"dtype": "<f4", b"shape": (3, 4)}})
    assert packb({"actions": a}) == openpi_bytes
    message = {"image": frames(1)[0], "state": np.float32(2.5), "prompt": "go", "n": [1, 2.0]}
    back = unpackb(packb(message))
    assert np.array_equal(back["image"], message["image"]) and back["image"].dtype == np.uint8
    assert back["state"] == 2.5 and back["state"].dtype == np.float32
    assert back["prompt"] == "go" and back["n"] == [1, 2.0]
    assert back["image"].flags.writeable


@pytest.mark.parametrize("bad, says", [
    ({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]}, "does not hold"),
    ({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}, "refused"),
    ({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|V8", b"shape": [1]}, "refused"),
    ({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [0] * 9}, "malformed"),
    ({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}, "malformed"),
    ({b"__ndarray__": True, b"data": b"", b"dtype": 5, b"shape": [0]}, "bad dtype"),
    ({b"__npgeneric__": True, b"data": b"x", b"dtype": "<f8"}, "malformed"),
])
def test_the_wire_refuses_arrays_out_of_format(bad, says):
    with pytest.raises(WireError, match=says):
        unpackb(msgpack.packb({"x": bad}))


def test_the_wire_refuses_what_is_not_a_message():
    for data in (b"\xc1", b"\x92\x01", "text", b"\x81\xa1a" * 3):
        with pytest.raises(WireError):
            unpackb(data)
    with pytest.raises(WireError, match="do not travel"):
        packb({"x": np.array([object()])})
    with pytest.raises(WireError, match="does not travel"):
        packb({"x": {1, 2}})


# ----------------------------------------------------------------------------- tap serve
def test_a_served_policy_acts_as_it_does_in_process(stage2, served):
    remote = load_policy(f"remote:{served}")
    rgb = frames(3)
    local = np.concatenate([stage2.predict(rgb[i:i + 1], instruction=[TEXT]) for i in range(3)])
    assert np.array_equal(remote.predict(rgb, instruction=[TEXT] * 3), local)
    assert remote.conditioning == stage2.conditioning and remote.name == stage2.name
    assert remote.metadata["image_size"] == [128, 128]
    # a frame of another size is resized to the size the server names before it travels
    big = np.repeat(np.repeat(rgb[:1], 2, axis=1), 2, axis=2)
    assert remote.predict(big, instruction=TEXT).shape == (1, 7)


def test_grad_cam_comes_from_where_the_weights_are(stage2, served):
    remote = load_policy(f"remote:{served}")
    rgb = frames(2)
    here = gradcam(stage2, rgb, instruction=[TEXT] * 2, target="gripper")
    there = gradcam(remote, rgb, instruction=[TEXT] * 2, target="gripper")  # on the server
    assert there.shape == here.shape
    np.testing.assert_allclose(there, here, rtol=1e-4, atol=1e-6 * here.max())
    # the attention pages' Grad-CAM (its defaults) reaches the server the same way
    cfg = AttentionConfig()
    np.testing.assert_allclose(attention_gradcam(remote, rgb, instruction=TEXT, config=cfg),
                               attention_gradcam(stage2, rgb, instruction=TEXT, config=cfg),
                               rtol=1e-3, atol=1e-5)
    with pytest.raises(RemoteError, match="must map target"):
        remote.infer({**remote.observation(rgb[0], instruction=TEXT),
                      "tap/gradcam": {"target": 3}})


def test_the_server_refuses_a_bad_request_by_name_and_keeps_serving(served):
    remote = RemotePolicy(served)
    with pytest.raises(RemoteError, match="failed: PolicyInputError: `observation/image` must be"):
        remote.infer({"prompt": TEXT})
    with pytest.raises(RemoteError, match="must be an instruction"):
        remote.infer({"observation/image": frames(1)[0], "prompt": 7})
    assert remote.chunk({"observation/image": frames(1)[0], "prompt": TEXT}).shape == (1, 7)


def test_an_api_key_is_asked_for_when_the_server_has_one(stage2, monkeypatch):
    with serving(stage2, api_key="s3cret") as url:
        with pytest.raises(RemoteError, match="could not talk.*401"):
            RemotePolicy(url)
        monkeypatch.setenv("TAP_REMOTE_KEY", "s3cret")
        assert RemotePolicy(url).predict(frames(1), instruction=TEXT).shape == (1, 7)


def test_tap_serve_serves_until_stopped(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "tap_core.cli", "serve",
                             str(CKPT / "stage2"), "--port", "0"], stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "MUJOCO_GL": "egl"})
    try:
        lines = [proc.stdout.readline(), proc.stdout.readline()]
        spec = lines[1].split()[-1]
        assert spec.startswith("remote:ws://127.0.0.1:"), lines
        assert load_policy(spec).predict(frames(1), instruction=TEXT).shape == (1, 7)
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0 and "served 1 requests" in out


# ----------------------------------------------------------------------------- chunks
def test_execute_k_runs_k_actions_of_each_chunk_then_asks_again():
    with chunk_server(horizon=4) as url:
        actor = RemotePolicy(url, execute="3").episode(TEXT)
        got = np.array([actor.act(obs(t)) for t in range(7)])
    assert got.shape == (7, 7)
    assert got[:, 0].tolist() == [0, 0, 0, 1, 1, 1, 2]  # the query each action came from
    assert got[:, 1].tolist() == [0, 1, 2, 0, 1, 2, 0]  # its place in that chunk
    assert actor.queries == 3


def test_temporal_ensembling_averages_the_chunks_that_cover_a_step():
    m = 0.5
    with chunk_server(horizon=3) as url:
        actor = RemotePolicy(url, ensemble=str(m)).episode(TEXT)
        got = np.array([actor.act(obs(t)) for t in range(4)])
    assert actor.queries == 4
    # step 3 is covered by the chunks of queries 1, 2, 3 (oldest first) at offsets 2, 1, 0
    w = np.exp(-m * np.arange(3))
    assert got[3, 0] == pytest.approx((w * [1, 2, 3]).sum() / w.sum())
    assert got[3, 1] == pytest.approx((w * [2, 1, 0]).sum() / w.sum())
    assert got[0, :2].tolist() == [0, 0]


def test_the_robot_state_and_the_instruction_travel_under_the_keys_named():
    server = chunk_server()
    with server as url:
        actor = RemotePolicy(url, camera="cam", state="obs/state", prompt="task",
                             size="64x64").episode(TEXT)
        actor.act(obs())
    seen = server.seen[0]
    assert sorted(seen) == ["cam", "obs/state", "task"]
    assert seen["cam"].shape == (64, 64, 3) and seen["task"] == TEXT
    assert seen["obs/state"].dtype == np.float32 and seen["obs/state"].tolist() == list(range(13))
    with server as url, pytest.raises(Exception, match="reads the robot state"):
        RemotePolicy(url, state="s").predict(frames(1), instruction=TEXT)


@pytest.mark.parametrize("options, says", [
    ({"execute": "0"}, "execute"), ({"execute": "2.5"}, "whole number"),
    ({"execute": "2", "ensemble": "0.1"}, "not both"), ({"size": "big"}, "size"),
    ({"timeout": "-1"}, "timeout"),
])
def test_options_out_of_range_are_refused_by_name(options, says):
    with chunk_server() as url, pytest.raises(ConfigError, match=says):
        RemotePolicy(url, **options)


# ----------------------------------------------------------------------------- a bad server
@pytest.mark.parametrize("answer, says", [
    (lambda o, n: None, "no reply within 0.5 s"),
    (lambda o, n: b"\xc1\xc1", "sent garbage"),
    (lambda o, n: "Traceback (most recent call last):\n  ...\nKeyError: 'image'", "KeyError"),
    (lambda o, n: packb({"actions": np.zeros((2, 3), np.float32)}), "expected a chunk"),
    (lambda o, n: packb({"actions": np.full(7, np.nan, np.float32)}), "not finite"),
    (lambda o, n: packb([1, 2]), "not a map"),
])
def test_a_server_that_hangs_or_sends_garbage_is_a_named_error(answer, says):
    with Scripted(answer) as url:
        policy = RemotePolicy(url, timeout="0.5")
        start = time.perf_counter()
        with pytest.raises(RemoteError, match=says):
            policy.predict(frames(1), instruction=TEXT)
        assert time.perf_counter() - start < 3


def test_no_server_or_bad_metadata_is_a_named_error():
    with pytest.raises(RemoteError, match="could not talk to a policy server at ws://127.0.0.1:9"):
        RemotePolicy("ws://127.0.0.1:9", timeout="1")
    with Scripted(lambda o, n: None, meta=b"\xc1") as url, pytest.raises(RemoteError):
        RemotePolicy(url, timeout="1")
    with Scripted(lambda o, n: None, meta={"conditioning": ["telepathy"]}) as url, \
            pytest.raises(RemoteError, match="conditioning"):
        RemotePolicy(url, timeout="1")


# ----------------------------------------------------------------------------- who may connect
def test_a_page_reaches_only_loopback_and_the_starters_allowlist(monkeypatch, tmp_path):
    monkeypatch.delenv("TAP_REMOTE_ALLOW", raising=False)
    for url in ("ws://127.0.0.1:8000", "ws://localhost:1", "ws://[::1]:8000", "ws://127.8.9.1"):
        assert PolicyRef.untrusted(f"remote:{url}", [tmp_path]).path == url
    for url in ("ws://10.0.0.5:8000", "ws://gpu-box:8000", "wss://example.org/policy"):
        with pytest.raises(ConfigError, match="not a policy server this workbench may reach"):
            PolicyRef.untrusted(f"remote:{url}", [tmp_path])
    monkeypatch.setenv("TAP_REMOTE_ALLOW", "gpu-box, 10.0.0.5:8000")
    assert PolicyRef.untrusted("remote:ws://gpu-box:9000", [tmp_path]).is_remote
    assert PolicyRef.untrusted("remote:ws://10.0.0.5:8000", [tmp_path]).is_remote
    with pytest.raises(ConfigError, match="may reach"):
        PolicyRef.untrusted("remote:ws://10.0.0.5:8001", [tmp_path])
    for bad in ("remote:http://127.0.0.1:8000", "remote:ws://u:p@127.0.0.1:8000",
                "remote:ws://127.0.0.1:99999"):
        with pytest.raises(ConfigError, match="bad policy server URL"):
            PolicyRef.untrusted(bad, [tmp_path])


def test_a_remote_spec_is_named_by_its_server_and_fingerprinted_by_its_spec():
    ref = PolicyRef.parse("remote:ws://127.0.0.1:8000?execute=4")
    assert ref.target == "remote_127_0_0_1_8000" and ref.files() == [] and ref.stamp() == 0.0
    assert PolicyRef.parse("remote:ws://h:1?name=act").target == "act"
    assert ref.fingerprint() != PolicyRef.parse("remote:ws://127.0.0.1:8000").fingerprint()


def test_a_chunked_actor_needs_an_instruction_policy(served):
    remote = RemotePolicy(served)
    assert isinstance(remote.episode(TEXT), ChunkedActor)
    assert PolicyServer(remote).metadata["extensions"] == []  # a served remote has no layers


# ----------------------------------------------------------------------------- rollouts
def test_a_served_policy_rolls_out_the_episode_it_rolls_out_in_process(served):
    from tap_core.evaluation.rollout import PolicyAgent, rollout
    from tap_core.sim import make_env

    env = make_env("put_carrot_on_plate", seed=0)
    env.max_steps = 12
    here = rollout(env, PolicyAgent(str(CKPT / "stage2.safetensors")), seed=3)
    there = rollout(env, PolicyAgent(f"remote:{served}?execute=1"), seed=3)
    assert np.array_equal(there.actions, here.actions) and there.success == here.success


def test_tap_evaluate_stores_a_served_policys_trials(served, tmp_path):
    from tap_core.cli import main
    from tap_core.store import ResultsStore

    store = f"sqlite:///{tmp_path / 'results.db'}"
    code = main(["evaluate", "--checkpoint", f"served=remote:{served}?execute=2",
                 "--tasks", "push_pumpkin_left", "--trials", "2", "--workers", "1",
                 "--store", store, "--keep-videos", "none"])
    assert code == 0
    rows = ResultsStore(store).results()
    assert len(rows) == 2 and set(rows["model"]) == {"served"}
