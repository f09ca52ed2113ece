"""Synthetic failure episodes for the failure-labelling tests: constructed traces (whose
failure type is known by construction), few-frame H.264 videos, and a small store."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tap_core.data.trace import Trace, save_trace
from tap_core.failures.suggest import suggest
from tap_core.store import LabelStore

DT = 0.2  # 5 Hz
HOME = np.array([0.30, 0.0, 0.20])
CARROT = np.array([0.35, 0.05, 0.02])  # target
PLATE = np.array([0.35, -0.12, 0.01])  # other
PEPPER = np.array([0.22, 0.12, 0.02])  # distractor
OPEN, CLOSED = 0.07, 0.03


def _path(points: list[np.ndarray], steps: list[int]) -> np.ndarray:
    """Piecewise-linear EE path through the points (steps[i] frames per segment)."""
    out = [points[0][None]]
    for a, b, n in zip(points[:-1], points[1:], steps, strict=True):
        w = np.linspace(0, 1, n + 1)[1:, None]
        out.append(a + w * (b - a))
    return np.concatenate(out)


def make_trace(kind: str, instruction: str = "put the carrot on the plate") -> Trace:
    """A 20-step trace of one failure type: distractor_grasp, closed_on_nothing, dropped,
    freeze, loop, wrong_direction, ignored."""
    n = 21
    objects = {
        "carrot": np.tile(CARROT, (n, 1)),
        "plate": np.tile(PLATE, (n, 1)),
        "pepper": np.tile(PEPPER, (n, 1)),
    }
    contacts = {k: np.zeros((n, 2), bool) for k in objects}
    grip = np.full(n, OPEN)
    cmd = np.ones(n - 1)
    above = CARROT + [0, 0, 0.005]
    if kind == "distractor_grasp":
        ee = _path([HOME, PEPPER, PEPPER + [0, 0, 0.1]], [10, 10])
        grip[11:], cmd[10:] = CLOSED, -1
        contacts["pepper"][12:] = True
        objects["pepper"][12:] = ee[12:]
    elif kind == "closed_on_nothing":
        ee = _path([HOME, above + [0.008, 0, 0], above + [0.008, 0, 0.1]], [10, 10])
        grip[11:], cmd[10:] = CLOSED - 0.02, -1
    elif kind == "dropped":
        ee = _path([HOME, CARROT, CARROT + [0, -0.08, 0.1]], [8, 12])
        grip[9:], cmd[8:] = CLOSED, -1
        contacts["carrot"][9:15] = True
        objects["carrot"][9:15] = ee[9:15]
        objects["carrot"][15:] = ee[14] * [1, 1, 0] + [0, 0, 0.02]
    elif kind == "freeze":
        ee = _path([HOME, HOME + [0.03, 0.02, -0.05], HOME + [0.03, 0.02, -0.05]], [6, 14])
    elif kind == "loop":
        a, b = HOME + [0, 0, -0.08], HOME + [0.1, 0.0, -0.08]
        ee = _path([a, b, a, b, a], [5, 5, 5, 5])
    elif kind == "wrong_direction":
        ee = _path([HOME, CARROT, CARROT + [0, 0.10, 0.05]], [8, 12])
        grip[9:], cmd[8:] = CLOSED, -1
        contacts["carrot"][9:] = True
        objects["carrot"][9:] = ee[9:]
    elif kind == "ignored":
        ee = _path([HOME, HOME + [-0.05, -0.1, 0.0], HOME + [-0.1, -0.12, 0.0]], [10, 10])
    else:
        raise ValueError(kind)
    return Trace(
        t=np.arange(n) * DT,
        ee_pos=ee,
        gripper_opening=grip,
        gripper_cmd=cmd,
        object_pos=objects,
        finger_contacts=contacts,
        roles={"carrot": "target", "plate": "other", "pepper": "distractor"},
        task="carrot_on_plate",
        instruction=instruction,
    )


def write_video(path: Path, n: int = 6, size: int = 64, seed: int = 0) -> Path:
    """A few-frame H.264 MP4 whose frames differ (a moving square)."""
    import imageio.v3 as iio

    rng = np.random.default_rng(seed)
    frames = np.zeros((n, size, size, 3), np.uint8)
    frames[:] = rng.integers(40, 200, 3, dtype=np.uint8)
    for i in range(n):
        frames[i, 8 + 4 * i : 20 + 4 * i, 10:22] = 255
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, frames, fps=5, codec="libx264")
    return path


def build_store(
    root: Path, kinds: tuple[str, ...] = ("distractor_grasp", "closed_on_nothing", "freeze")
) -> LabelStore:
    """A SQLite store at root/results.db with one failed episode per kind (video, trace and
    suggestion beside it) and one successful episode."""
    store = LabelStore(f"sqlite:///{root / 'results.db'}")
    for i, kind in enumerate(kinds):
        trace = make_trace(kind)
        rel = Path("videos") / f"ep{i}"
        write_video(root / rel.with_suffix(".mp4"), n=trace.num_steps + 1, seed=i)
        save_trace(trace, root / rel.with_suffix(".npz"))
        store.add_episode(
            model=("tap", "bc")[i % 2],
            checkpoint=f"ckpt{i % 2}",
            task="carrot_on_plate",
            scenario=("standard", "distractors")[i % 2],
            seed=i,
            trial=i,
            success=False,
            partial=False,
            steps=trace.num_steps,
            video=str(rel.with_suffix(".mp4")),
            trace=str(rel.with_suffix(".npz")),
            suggestion=suggest(trace).to_dict(),
            instruction=trace.instruction,
            extras={"kind": kind},
        )
    store.add_episode(
        model="tap",
        task="carrot_on_plate",
        scenario="standard",
        seed=99,
        trial=99,
        success=True,
        partial=True,
        steps=20,
    )
    return store
