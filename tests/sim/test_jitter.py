"""TAP_PHYSICS_JITTER: off, the physics is exactly today's; on, a seeded last-bit change after
every physics step that is reproducible for one seed and that contact grows into a visible
difference, as another CPU's rounding does."""

from __future__ import annotations

import numpy as np
import pytest

from tap_core.errors import ConfigError
from tap_core.sim import make_env
from tap_core.sim.jitter import JITTER_VAR, jitter_scale
from tap_core.sim.robot import HOME_EE_POS

# down onto the table and sideways, closing the gripper half way: contact within a few steps
PUSH = np.array([0.0, 0.02, -0.03, 0.0, 0.0, 0.0, 0.5])


def positions(env) -> np.ndarray:
    return np.concatenate([env.ee_pos(), *(env.object_pos(n) for n in env.roles)])


def run(monkeypatch, jitter: str | None, steps: int, seed: int = 3) -> tuple[np.ndarray, list]:
    """The physics state after reset and after each step, and the positions after reset and
    at the end."""
    if jitter is None:
        monkeypatch.delenv(JITTER_VAR, raising=False)
    else:
        monkeypatch.setenv(JITTER_VAR, jitter)
    env = make_env("push_pumpkin_left", seed=seed, image_size=32, render_seg=False)
    try:
        env.reset(seed=seed)
        states, start = [env.physics_state()], positions(env)
        for _ in range(steps):
            env.step(PUSH, render=False)
            states.append(env.physics_state())
        return np.array(states), [start, positions(env)]
    finally:
        env.close()


def test_off_is_todays_physics_bit_for_bit(monkeypatch) -> None:
    plain, _ = run(monkeypatch, None, 3)
    zero, _ = run(monkeypatch, "0", 3)
    np.testing.assert_array_equal(plain, zero)


def test_on_is_a_last_bit_change_reproducible_per_seed(monkeypatch) -> None:
    plain, (plain_start, _) = run(monkeypatch, None, 12)
    once, (start, _) = run(monkeypatch, "1e-9", 12)
    again, _ = run(monkeypatch, "1e-9", 12)
    np.testing.assert_array_equal(once, again)  # its own seeded generator
    other, _ = run(monkeypatch, "1e-9", 12, seed=4)
    assert not np.array_equal(other[0], once[0])  # (another layout: only to tell seeds apart)
    # the settled start already differs from today's, by micrometres (the drop onto the table)
    assert not np.array_equal(once[0], plain[0])
    assert np.abs(start - plain_start).max() < 1e-4
    assert np.abs(once[1:] - plain[1:]).max() > 0


def test_chaos_grows_it_into_millimetres(monkeypatch) -> None:
    """A much larger relative change (1e-5) stands in for many steps of growth: it moves the
    arm's end effector measurably within a dozen steps, where 0 moves it not at all."""
    _, (_, plain) = run(monkeypatch, None, 12)
    _, (_, small) = run(monkeypatch, "1e-9", 12)
    _, (_, large) = run(monkeypatch, "1e-5", 12)
    assert 0 < np.abs(small - plain).max() < np.abs(large - plain).max()
    assert np.linalg.norm(plain[:3] - HOME_EE_POS) > 0.01  # the arm did move


@pytest.mark.parametrize("raw", ["nan", "-1e-9", "1", "inf", "tiny"])
def test_a_bad_value_is_refused_by_name(monkeypatch, raw: str) -> None:
    monkeypatch.setenv(JITTER_VAR, raw)
    with pytest.raises(ConfigError, match=JITTER_VAR):
        jitter_scale()
    with pytest.raises(ConfigError, match=JITTER_VAR):
        make_env("push_pumpkin_left", seed=0, image_size=32, render_seg=False)
