"""`tap serve` and `remote:` against the real openpi-client and openpi-server (0.1.2 / 0.1.0).

They pin numpy < 2, so they run in a venv of their own built by `bash scripts/openpi_compat.sh
--build-only` (default $HOME/.cache/tap-workbench/openpi-venv, or $OPENPI_VENV); without it
these tests skip and say so (CI builds it)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from tap_core.checkpoint import load
from tap_core.policies import NativePolicy
from tap_core.policies.remote import RemoteError, RemotePolicy
from tap_core.sim.env import Observation

ROOT = Path(__file__).resolve().parents[2]
VENV = Path(os.environ.get("OPENPI_VENV")
            or Path.home() / ".cache" / "tap-workbench" / "openpi-venv")
PYTHON = VENV / "bin" / "python"
TEXT = "put the carrot on the plate"


def _ready() -> bool:
    if not PYTHON.is_file():
        return False
    probe = subprocess.run([str(PYTHON), "-c", "import openpi_client.websocket_client_policy, "
                            "openpi_server.websocket_policy_server"],
                           capture_output=True, timeout=60)
    return probe.returncode == 0


pytestmark = pytest.mark.skipif(
    not _ready(), reason=f"no openpi venv at {VENV}: build it with "
                         "`bash scripts/openpi_compat.sh --build-only` (or set OPENPI_VENV)")

CLIENT = textwrap.dedent("""
    import json, sys
    import numpy as np
    from openpi_client import websocket_client_policy
    client = websocket_client_policy.WebsocketClientPolicy(host=sys.argv[1], port=int(sys.argv[2]))
    img = np.random.default_rng(0).integers(0, 256, (128, 128, 3), dtype=np.uint8)
    out = client.infer({"observation/image": img, "prompt": sys.argv[3]})
    print(json.dumps({"meta": client.get_server_metadata(), "actions": out["actions"].tolist(),
                      "dtype": str(out["actions"].dtype), "timing": sorted(out["server_timing"])}))
""")

SERVER = textwrap.dedent("""
    import sys
    import numpy as np
    from openpi_client.base_policy import BasePolicy
    from openpi_server.websocket_policy_server import WebsocketPolicyServer

    class Scripted(BasePolicy):
        # a chunk of 4 that echoes what it was sent: image mean, state sum, place, prompt length
        def infer(self, obs):
            chunk = np.zeros((4, 8), np.float32)
            chunk[:, 0] = obs["observation/image"].mean()
            chunk[:, 1] = obs["observation/state"].sum()
            chunk[:, 2] = np.arange(4)
            chunk[:, 3] = len(obs["prompt"])
            return {"actions": chunk}

    WebsocketPolicyServer(Scripted(), host="127.0.0.1", port=int(sys.argv[1]),
                          metadata={"policy": "scripted"}).serve_forever()
""")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_real_openpi_client_talks_to_tap_serve():
    serve = subprocess.Popen([sys.executable, "-m", "tap_core.cli", "serve",
                              str(ROOT / "fixtures" / "checkpoints" / "stage2"), "--port", "0"],
                             stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "MUJOCO_GL": "egl"})
    try:
        serve.stdout.readline()
        port = serve.stdout.readline().strip().rsplit(":", 1)[1]
        out = subprocess.run([str(PYTHON), "-c", CLIENT, "127.0.0.1", port, TEXT],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr[-2000:]
        got = json.loads(out.stdout)
    finally:
        serve.terminate()
        serve.communicate(timeout=30)
    img = np.random.default_rng(0).integers(0, 256, (1, 128, 128, 3), dtype=np.uint8)
    local = NativePolicy(load(ROOT / "fixtures" / "checkpoints" / "stage2.safetensors"))
    expected = local.predict(img, instruction=[TEXT])
    assert got["dtype"] == "float32" and np.array(got["actions"]).shape == (1, 7)
    np.testing.assert_allclose(np.array(got["actions"]), expected, rtol=1e-5, atol=1e-6)
    assert got["meta"]["policy"] == "stage2" and got["meta"]["conditioning"] == ["instruction"]
    assert got["timing"] == ["infer_ms"]


def test_remote_talks_to_the_real_openpi_server():
    port = free_port()
    server = subprocess.Popen([str(PYTHON), "-c", SERVER, str(port)], stderr=subprocess.PIPE)
    try:
        for _ in range(100):
            try:
                policy = RemotePolicy(f"ws://127.0.0.1:{port}", state="observation/state",
                                      execute="2", timeout="10")
                break
            except RemoteError:
                time.sleep(0.2)
        else:
            pytest.fail("the openpi server did not start")
        assert policy.name == "scripted"
        frame = np.full((128, 128, 3), 10, np.uint8)
        state = np.ones(13)
        actor = policy.episode(TEXT)
        got = np.array([actor.act(Observation(frame, None, state)) for _ in range(3)])
        assert actor.queries == 2
        np.testing.assert_allclose(got[:, 0], 10)
        np.testing.assert_allclose(got[:, 1], 13)
        assert got[:, 2].tolist() == [0, 1, 0] and got[:, 3].tolist() == [len(TEXT)] * 3
        # openpi sends a failure as its traceback's text, then closes: a named error here
        with pytest.raises(RemoteError, match="failed: KeyError: 'observation/state'"):
            policy.infer({"observation/image": frame, "prompt": TEXT})
    finally:
        server.terminate()
        server.wait(timeout=30)
