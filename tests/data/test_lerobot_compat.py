"""Our LeRobot v3.0 export / import against the real library (lerobot 0.6.1).

LeRobot cannot share the project's venv (Python >= 3.12, its own torch), so it runs in a
separate venv built by `bash scripts/lerobot_compat.sh` (default
$HOME/.cache/tap-workbench/lerobot-venv, or $LEROBOT_VENV). Without that venv the tests skip."""

from __future__ import annotations

import json
import os
import subprocess
import textwrap
from pathlib import Path

import numpy as np
import pytest

from tap_core.data.episode import Episode, read_episode
from tap_core.data.lerobot import export_lerobot, import_lerobot

VENV = Path(os.environ.get("LEROBOT_VENV")
            or Path.home() / ".cache" / "tap-workbench" / "lerobot-venv")
PYTHON = VENV / "bin" / "python"

def _lerobot_ready() -> bool:
    """A venv whose Python imports lerobot (a half-built one does not count)."""
    if not PYTHON.is_file():
        return False
    probe = subprocess.run([str(PYTHON), "-c", "import lerobot.datasets.lerobot_dataset"],
                           capture_output=True, timeout=120)
    return probe.returncode == 0


pytestmark = pytest.mark.skipif(
    not _lerobot_ready(),
    reason=f"no working LeRobot venv at {VENV}: build it with `make lerobot-compat` "
           "(or set LEROBOT_VENV)")

READ_SCRIPT = textwrap.dedent("""
    import json, sys
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset(repo_id="local/x", root=sys.argv[1], video_backend="pyav")
    actions = [ds[i]["action"].tolist() for i in range(len(ds))]
    item = ds[int(sys.argv[2])]
    img = (item["observation.images.image"] * 255).round().byte().permute(1, 2, 0).tolist()
    print(json.dumps({"episodes": ds.num_episodes, "frames": ds.num_frames,
                      "fps": ds.fps, "actions": actions, "pixels": img,
                      "task": item["task"]}))
""")

WRITE_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    features = {
        "observation.images.image": {"dtype": "video", "shape": (64, 64, 3),
                                     "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (13,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id="local/y", fps=5, features=features, root=sys.argv[1],
                               robot_type="widowx_250", use_videos=True)
    yy, xx = np.mgrid[:64, :64]
    for e, n in enumerate((6, 8)):
        for i in range(n):
            img = np.stack([(xx * 3 + 5 * i) % 256, (yy * 2) % 256,
                            np.full_like(xx, 60 + 10 * e)], -1).astype(np.uint8)
            ds.add_frame({"observation.images.image": img,
                          "observation.state": np.full(13, e + i / 10, np.float32),
                          "action": np.full(7, (e + 1) * 0.01 + i * 0.001, np.float32),
                          "next.success": np.array([e == 0 and i == n - 1]),
                          "task": "lift the green block"})
        ds.save_episode()
    ds.finalize()
""")


def _run(script: str, *args: str, tmp_path: Path) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
           "HF_LEROBOT_HOME": str(tmp_path / "hf_lerobot"), "HF_HOME": str(tmp_path / "hf")}
    proc = subprocess.run([str(PYTHON), "-c", script, *args], capture_output=True, text=True,
                          env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc.stdout


def _episodes(n: int = 3) -> list[Episode]:
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:64, :64]
    out = []
    for e in range(n):
        t = 4 + e
        frames = np.stack([np.stack([(xx * 3 + 5 * i + e) % 256, (yy * 2) % 256,
                                     np.full_like(xx, 60 + 4 * i)], -1)
                           for i in range(t + 1)]).astype(np.uint8)
        out.append(Episode(frames=frames, actions=rng.uniform(-0.05, 0.05, (t, 7)),
                           states=rng.normal(size=(t + 1, 13)),
                           instruction="put the carrot on the plate", source="expert"))
    return out


@pytest.mark.parametrize("codec", ["auto", "h264"])
def test_lerobot_reads_our_export(tmp_path, codec):
    eps = _episodes()
    root = export_lerobot(eps, tmp_path / "ds", codec=codec)
    probe = sum(len(e.frames) for e in eps[:2]) + 2  # third episode, frame 2
    got = json.loads(_run(READ_SCRIPT, str(root), str(probe), tmp_path=tmp_path)
                     .strip().splitlines()[-1])
    assert got["episodes"] == 3
    assert got["frames"] == sum(len(e.frames) for e in eps)  # T+1 frames each (hold pad)
    assert got["fps"] == 5
    ours = np.concatenate([np.concatenate([e.actions, [[0, 0, 0, 0, 0, 0, e.actions[-1, 6]]]])
                           for e in eps]).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(got["actions"], dtype=np.float32), ours)
    pixels = np.asarray(got["pixels"], dtype=np.int32)
    assert np.abs(pixels - eps[2].frames[2]).mean() < 4.0
    assert got["task"] == "put the carrot on the plate"


def test_we_import_a_lerobot_written_dataset(tmp_path):
    root = tmp_path / "lerobot_ds"
    _run(WRITE_SCRIPT, str(root), tmp_path=tmp_path)
    paths = import_lerobot(root, tmp_path / "imported")
    assert len(paths) == 2
    yy, xx = np.mgrid[:64, :64]
    for e, (path, n) in enumerate(zip(paths, (6, 8), strict=True)):
        ep = read_episode(path)
        assert ep.frames.shape == (n, 64, 64, 3) and ep.actions.shape == (n - 1, 7)
        want = np.stack([np.full(7, (e + 1) * 0.01 + i * 0.001, np.float32)
                         for i in range(n - 1)])
        np.testing.assert_array_equal(ep.actions, want)
        np.testing.assert_array_equal(ep.states[:, 0], np.float32([e + i / 10 for i in range(n)]))
        img = np.stack([(xx * 3 + 5 * 3) % 256, (yy * 2) % 256,
                        np.full_like(xx, 60 + 10 * e)], -1)
        assert np.abs(ep.frames[3].astype(np.int32) - img).mean() < 6.0
        assert ep.instruction == "lift the green block" and ep.source == "expert"
        assert ep.meta["success"] is (e == 0)
