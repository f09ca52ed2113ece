"""Replay cameras: rendering them leaves the policy's observation and the physics untouched,
and a projected end effector lands on the gripper in each camera's segmentation."""

from __future__ import annotations

import numpy as np
import pytest

from tap_core.data.record import record_episode
from tap_core.sim import make_env, make_expert
from tap_core.sim.env import CAT
from tap_core.sim.overlays import FrameFacts, arrow_pixels
from tap_core.sim.render import FrameRenderer
from tap_core.sim.views import CloseupCamera, View


def _episode(task: str, seed: int, steps: int, extra_cameras: bool):
    env = make_env(task, seed=seed)
    obs = env.reset(seed=seed)
    renderer, closeup, shots = None, CloseupCamera(), []
    if extra_cameras:
        renderer = FrameRenderer(env.model, 384, "third_person", True)

    def on_step(t, action, info) -> None:
        if renderer is not None:
            target = env.object_pos(next(n for n, r in env.roles.items() if r == "target"))
            for cam in (None, closeup.aim(env.ee_pos(), target)):
                rgb, seg = renderer.render(env.data, env.seg_lut, cam)
                shots.append((rgb, seg, renderer.view(), env.ee_pos()))

    rec = record_episode(env, make_expert(env), obs, steps=steps, on_step=on_step)
    if renderer is not None:
        renderer.close()
    env.close()
    return rec, shots


def test_extra_cameras_change_neither_observation_nor_physics() -> None:
    plain, _ = _episode("put_carrot_on_plate", 4, 12, extra_cameras=False)
    watched, shots = _episode("put_carrot_on_plate", 4, 12, extra_cameras=True)
    assert len(shots) == 24 and shots[0][0].shape == (384, 384, 3)
    for a, b in zip(plain.frames, watched.frames, strict=True):
        np.testing.assert_array_equal(a, b)  # the 128 px observation the policy sees
    np.testing.assert_array_equal(np.stack(plain.states), np.stack(watched.states))


def _on_gripper(seg: np.ndarray, px: np.ndarray, margin: int = 2) -> bool:
    """Whether a pixel lies on the gripper's silhouette: inside the box around its pixels
    in the segmentation (the EE point sits between the finger pads, where an open gripper
    shows the table through its gap)."""
    ys, xs = np.nonzero(seg == CAT["gripper"])
    if not len(xs):
        return False
    x, y = px
    return bool(xs.min() - margin <= x <= xs.max() + margin
                and ys.min() - margin <= y <= ys.max() + margin)


@pytest.mark.parametrize("task", ["put_carrot_on_plate", "push_pumpkin_left"])
def test_arrow_starts_on_the_gripper_in_both_cameras(task) -> None:
    _, shots = _episode(task, 2, 8, extra_cameras=True)
    for _rgb, seg, view, ee in shots:
        action = np.r_[0.03, -0.02, 0.01, 0, 0, 0, 1.0]
        start, tip = arrow_pixels(FrameFacts(0, 1, view, ee, action, seg, None), 4.0)
        assert _on_gripper(seg, start), (task, start)
        assert np.linalg.norm(tip - start) > 10  # a visible arrow
    # and the check can fail: a point 15 cm away from the gripper is not on it
    _rgb, seg, view, ee = shots[0]
    uv, _ = view.project(ee + np.array([0.15, 0.0, -0.1]))
    assert not _on_gripper(seg, uv[0])


def test_view_projects_like_a_pinhole() -> None:
    view = View(np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
                np.array([0, 0, -1.0]), 90.0, 100)
    uv, depth = view.project(np.array([[0, 0, -1.0], [1.0, 1.0, -1.0], [0, 0, 1.0]]))
    np.testing.assert_allclose(uv[:2], [[50, 50], [100, 0]], atol=1e-9)
    assert depth[0] == 1.0 and depth[2] < 0
