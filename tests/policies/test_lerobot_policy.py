"""A LeRobot policy from outside, end to end: expert demos from `tap collect expert`, exported
with `tap data export-lerobot`, a tiny ACT trained by LeRobot's own `lerobot-train` on CPU,
served by scripts/serve_lerobot.py in the LeRobot venv and driven as a `remote:` policy.

The LeRobot venv (`make lerobot-compat`; $LEROBOT_VENV) holds lerobot 0.6.1 with its training
extra, websockets and msgpack; without it the tests skip. The trained checkpoint is kept under
$HOME/.cache/tap-workbench/lerobot-act/<hash of the recipe> (or $LEROBOT_ACT_CACHE), so a second
run only serves it."""

from __future__ import annotations

import hashlib
import json
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from tap_core.cli import main
from tap_core.policies import load_policy
from tap_core.policies.remote import RemoteError, RemotePolicy
from tap_core.sim import make_env

ROOT = Path(__file__).resolve().parents[2]
SERVER = ROOT / "scripts" / "serve_lerobot.py"
VENV = Path(os.environ.get("LEROBOT_VENV")
            or Path.home() / ".cache" / "tap-workbench" / "lerobot-venv")
PYTHON = VENV / "bin" / "python"
CACHE = Path(os.environ.get("LEROBOT_ACT_CACHE")
             or Path.home() / ".cache" / "tap-workbench" / "lerobot-act")
TASK = "put_carrot_on_plate"
DEMOS = ["--task", TASK, "--episodes", "3", "--seed", "0"]  # `tap collect expert`
CHUNK = 10
TRAIN = [  # `lerobot-train`: a tiny ACT, no pretrained weights, a few CPU steps
    "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
    "--policy.pretrained_backbone_weights=null", "--policy.dim_model=64", "--policy.n_heads=2",
    "--policy.dim_feedforward=128", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
    "--policy.n_vae_encoder_layers=1", "--policy.latent_dim=8", f"--policy.chunk_size={CHUNK}",
    f"--policy.n_action_steps={CHUNK}", "--batch_size=4", "--steps=20", "--num_workers=0",
    "--save_freq=20", "--log_freq=10", "--seed=0", "--wandb.enable=false",
    "--dataset.video_backend=pyav",
]
ENV = {"HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "WANDB_MODE": "disabled",
       "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # one thread: 2 shared cores


def _lerobot_ready() -> bool:
    """A venv whose Python imports what training and serving need."""
    if not PYTHON.is_file():
        return False
    probe = subprocess.run([str(PYTHON), "-c", "import lerobot.policies.factory, accelerate, "
                            "websockets.sync.server, msgpack"], capture_output=True, timeout=300)
    return probe.returncode == 0


pytestmark = pytest.mark.skipif(
    not _lerobot_ready(),
    reason=f"no LeRobot venv with lerobot[training], websockets and msgpack at {VENV}: build it "
           "with `make lerobot-compat` (or set LEROBOT_VENV)")


def _recipe_hash() -> str:
    lerobot = subprocess.run([str(PYTHON), "-c", "import lerobot; print(lerobot.__version__)"],
                             capture_output=True, text=True, timeout=300).stdout.strip()
    text = json.dumps({"demos": DEMOS, "train": TRAIN, "lerobot": lerobot})
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def train_act(out: Path, work: Path) -> Path:
    """Collect, export and train; the checkpoint's pretrained_model folder at `out`."""
    demos, dataset = work / "demos", work / "lerobot_ds"
    assert main(["collect", "expert", *DEMOS, "--out", str(demos)]) == 0
    assert main(["data", "export-lerobot", "--episodes", str(demos), "--out", str(dataset),
                 "--codec", "h264"]) == 0
    env = {**os.environ, **ENV, "HF_LEROBOT_HOME": str(work / "hf_lerobot"),
           "HF_HOME": str(work / "hf")}
    start = time.perf_counter()
    proc = subprocess.run([str(VENV / "bin" / "lerobot-train"), "--dataset.repo_id=local/tap",
                           f"--dataset.root={dataset}", f"--output_dir={work / 'run'}", *TRAIN],
                          capture_output=True, text=True, env=env, cwd=work, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    seconds = time.perf_counter() - start
    staged = out.with_name(out.name + f".{os.getpid()}")
    shutil.copytree(work / "run" / "checkpoints" / "last" / "pretrained_model", staged)
    (staged / "tap_recipe.json").write_text(json.dumps(
        {"demos": DEMOS, "train": TRAIN, "train_seconds": round(seconds, 1)}, indent=1))
    try:
        staged.rename(out)  # whole or not at all: a parallel run may have won
    except OSError:
        shutil.rmtree(staged)
    return out


@pytest.fixture(scope="module")
def act_checkpoint(tmp_path_factory) -> Path:
    out = CACHE / _recipe_hash() / "pretrained_model"
    if not (out / "config.json").is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        train_act(out, tmp_path_factory.mktemp("act"))
    return out


def start_server(checkpoint: Path, timeout: float = 300) -> tuple[subprocess.Popen, str]:
    """scripts/serve_lerobot.py on a free port; its ws:// URL once it says it is ready."""
    proc = subprocess.Popen([str(PYTHON), str(SERVER), str(checkpoint), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, **ENV})
    lines: queue.Queue[str | None] = queue.Queue()

    def read() -> None:
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    seen, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=1)
        except queue.Empty:
            continue
        if line is None:
            break
        seen.append(line)
        if line.startswith("use it as"):
            return proc, line.split()[-1].removeprefix("remote:")
    proc.kill()
    raise AssertionError("serve_lerobot.py did not come up:\n" + "".join(seen)[-4000:])


@pytest.fixture(scope="module")
def served(act_checkpoint) -> Iterator[str]:
    proc, url = start_server(act_checkpoint)
    try:
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=30)


# ----------------------------------------------------------------------------- the tests
def test_the_server_names_the_keys_its_policy_reads(served):
    policy = RemotePolicy(served)
    meta = policy.metadata
    assert meta["policy"] == "lerobot_act" and meta["type"] == "act"
    assert meta["camera"] == "observation.images.image"
    assert meta["state"] == "observation.state" and meta["prompt"] == "task"
    assert meta["image_size"] == [128, 128] and meta["conditioning"] == ["instruction"]
    assert meta["action_horizon"] == CHUNK and meta["action_dim"] == 7
    assert meta["input_features"]["observation.state"] == {"type": "STATE", "shape": [13]}
    assert meta["input_features"]["observation.images.image"]["type"] == "VISUAL"
    assert meta["output_features"] == {"action": {"type": "ACTION", "shape": [7]}}
    # the client took its keys from the metadata
    assert policy.keys["camera"] == meta["camera"] and policy.keys["prompt"] == "task"
    assert policy.state_key == "observation.state" and policy.size == (128, 128)
    policy.close()


def test_an_episode_of_the_served_act_acts_in_the_sim(served):
    policy = load_policy(f"remote:{served}?execute=5")
    env = make_env(TASK, seed=1)
    obs = env.reset(seed=1)
    actor = policy.episode(env.instruction)
    start = time.perf_counter()
    for _ in range(12):
        action = actor.act(obs)
        assert action.shape == (7,) and np.isfinite(action).all()
        obs, _ = env.step(action)
    step_ms = 1000 * (time.perf_counter() - start) / 12
    assert actor.queries == 3  # a chunk of 10, 5 of each executed
    request = policy.observation(obs.rgb, instruction=env.instruction, state=obs.state)
    start = time.perf_counter()
    chunk = policy.chunk(request)
    query_ms = 1000 * (time.perf_counter() - start)
    assert chunk.shape == (CHUNK, 7) and chunk.dtype == np.float32
    print(f"served ACT: a query {query_ms:.0f} ms; {step_ms:.0f} ms a step (sim included, "
          "a query every 5 steps)")
    policy.close()


def test_a_request_missing_a_key_gets_a_named_error_and_the_server_goes_on(served):
    policy = RemotePolicy(served)
    frame = np.zeros((128, 128, 3), np.uint8)
    with pytest.raises(RemoteError, match=r"lacks `observation\.state`"):
        policy.infer({"observation.images.image": frame, "task": "go"})
    with pytest.raises(RemoteError, match=r"`observation\.state` must be a float array of shape"):
        policy.infer({"observation.images.image": frame, "observation.state": np.zeros(5),
                      "task": "go"})
    with pytest.raises(RemoteError, match=r"`observation\.images\.image` must be a uint8 frame"):
        policy.infer({"observation.images.image": frame.astype(np.float32),
                      "observation.state": np.zeros(13, np.float32), "task": "go"})
    small = np.zeros((64, 64, 3), np.uint8)  # resized to the trained size on the server
    out = policy.infer({"observation.images.image": small,
                        "observation.state": np.zeros(13, np.float32), "task": "go"})
    assert out["actions"].shape == (CHUNK, 7) and np.isfinite(out["actions"]).all()
    policy.close()


def test_a_checkpoint_whose_stats_miss_a_feature_is_refused_by_name(act_checkpoint, tmp_path):
    """The known pitfall: stats saved under another name than the feature's, so LeRobot would
    skip normalising it without a word. The server refuses to start and names it."""
    bad = tmp_path / "renamed_stats"
    shutil.copytree(act_checkpoint, bad)
    (stats_file,) = bad.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")
    stats = load_file(stats_file)
    save_file({k.replace("observation.state.", "observation.robot_state."): v
               for k, v in stats.items()}, stats_file)
    proc = subprocess.run([str(PYTHON), str(SERVER), str(bad), "--port", "0"],
                          capture_output=True, text=True, env={**os.environ, **ENV}, timeout=300)
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "use it as" not in proc.stdout
    assert "refused:" in proc.stderr and "observation.state (MEAN_STD)" in proc.stderr
    assert "policy_preprocessor" in proc.stderr and "observation.robot_state" in proc.stderr


def test_tap_evaluate_runs_the_served_act(served, tmp_path, capsys):
    """Rollouts act through `policy.episode()`: the robot state and the chunk rule travel."""
    from tap_core.store import LabelStore

    url = f"sqlite:///{tmp_path / 'results.db'}"
    argv = ["evaluate", "--checkpoint", f"act=remote:{served}?execute=5", "--tasks", TASK,
            "--trials", "2", "--workers", "1", "--store", url, "--keep-videos", "none"]
    assert main(argv) == 0, capsys.readouterr().err[-2000:]
    rows = LabelStore(url).results()
    assert len(rows) == 2 and set(rows.model) == {"act"}



def test_a_process_that_holds_a_remote_policy_exits(served):
    code = (f"from tap_core.policies import load_policy; "
            f"policy = load_policy('remote:{served}'); print(policy.name)")
    try:
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              timeout=45)
    except subprocess.TimeoutExpired:
        pytest.fail("a process holding a RemotePolicy hangs at exit")
    assert proc.returncode == 0 and "lerobot_act" in proc.stdout, proc.stderr[-2000:]
