"""Shared fixtures: synthetic episodes where the action is a known function of the frames."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

# one thread per test process: on 2 shared cores this is several times faster
torch.set_num_threads(1)

from tap_core.data.episode import Episode, write_episode  # noqa: E402

SMALL_MODEL = {"image_size": 32, "encoder_channels": [16, 32], "feature_channels": 32,
               "token_grid": 4, "d_model": 32, "n_layers": 1, "n_heads": 2, "head_hidden": 64}


def square_episode(rng: np.random.Generator, steps: int = 20, size: int = 32, side: int = 6,
                   step_px: float = 4.0, instruction: str = "", source: str = "play",
                   task: str = "") -> Episode:
    """A white square that moves by (dx, dy) = a_t[:2] pixels; a_t[6] = its brightness step."""
    pos = rng.uniform(side, size - 2 * side, 2)
    frames, actions, states = [], [], []
    for t in range(steps + 1):
        img = np.zeros((size, size, 3), np.uint8)
        x, y = np.round(pos).astype(int)
        img[y : y + side, x : x + side] = 255
        frames.append(img)
        states.append(np.r_[pos, np.zeros(11)])
        if t < steps:
            d = rng.uniform(-step_px, step_px, 2)
            d = np.clip(pos + d, 1, size - side - 1) - pos
            actions.append(np.r_[d, np.zeros(4), 0.0])
            pos = pos + d
    return Episode(frames=np.stack(frames), actions=np.array(actions, np.float32),
                   states=np.array(states, np.float32), instruction=instruction, task=task,
                   source=source, seed=int(rng.integers(1 << 30)))


@pytest.fixture
def square_data(tmp_path):
    """A dataset root with 34 square episodes: 30 unlabeled play, 4 with an instruction."""
    rng = np.random.default_rng(0)
    root = tmp_path / "squares"
    for i in range(30):
        write_episode(root, square_episode(rng), name=f"play-{i:03d}")
    for i in range(4):
        ep = square_episode(rng, instruction="move the square", source="expert", task="square")
        write_episode(root, ep, name=f"expert-{i:03d}")
    return root


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The files that hold a `slow` test run first, each file's tests together and in order: the
    xdist workers (`--dist loadfile`, a whole file each) then take the longest files first and
    the short ones fill in after. `make test` passes `--no-loadscope-reorder`, or xdist would
    sort the files by their number of tests and hand out the long files of one test last."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)  # stable


REQUIRE_ENV = "TAP_REQUIRE"  # e.g. "postgres,browser,ray" (set by .ci/run)


def required(name: str) -> bool:
    """Whether TAP_REQUIRE names `name`: then its tests must run, not skip."""
    wanted = {w.strip().lower() for w in os.environ.get(REQUIRE_ENV, "").split(",")}
    return name.lower() in wanted


def require_or_skip(name: str, reason: str) -> None:
    """Skip the test for `reason`, or fail it when TAP_REQUIRE names `name`: CI proves that
    the PostgreSQL, browser and Ray tests ran instead of skipping quietly."""
    if required(name):
        pytest.fail(f"{REQUIRE_ENV} requires {name!r}, but: {reason}", pytrace=False)
    pytest.skip(reason)


def run_app(monkeypatch, page: str, workspace):
    """Run a page with AppTest on `workspace` (headless MuJoCo)."""
    from streamlit.testing.v1 import AppTest

    monkeypatch.setenv("TAP_WORKSPACE", str(workspace))
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    return AppTest.from_file(page, default_timeout=120).run()
