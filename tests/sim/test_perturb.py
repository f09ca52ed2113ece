"""Perturbations change what they claim and nothing else; bad values raise clear errors."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from tap_core.errors import SimError, TapError
from tap_core.evaluation.grids import SWEEP_DIMENSIONS, parse_sweep
from tap_core.sim import (
    CATEGORIES,
    SCENARIOS,
    Perturbation,
    level_perturbation,
    make_env,
    scenario_perturbation,
)
from tap_core.sim.perturb import DIMENSIONS, LEVEL_DIMENSIONS, TABLECLOTHS

TASK, SEED = "put_carrot_on_plate", 4
DISTRACTOR = CATEGORIES.index("distractor")


def _run(perturbation):
    env = make_env(TASK, perturbation, seed=SEED, image_size=64)
    obs = env.reset()
    out = (obs, {n: env.object_pos(n) for n in env.roles if env.roles[n] != "distractor"},
           env.joints(), env)
    return out


@pytest.fixture(scope="module")
def standard():
    return _run(None)


def _same_poses(a: dict, b: dict, atol: float = 1e-4) -> bool:
    return a.keys() == b.keys() and all(np.allclose(a[k], b[k], atol=atol) for k in a)


def test_presets_are_the_papers_five() -> None:
    assert list(SCENARIOS) == ["standard", "initial_state", "distractors", "background",
                               "viewpoint"]
    assert [len(SCENARIOS[n]) for n in SCENARIOS] == [1, 1, 5, 4, 4]
    for combo in SCENARIOS["distractors"].variants:
        assert 3 <= len(combo.distractors) <= 5
    assert scenario_perturbation("viewpoint", 6) == SCENARIOS["viewpoint"].variant(2)
    # 20 trials: 4 per distractor set, 5 per tablecloth / camera (the paper's split)
    trials = [scenario_perturbation("distractors", i) for i in range(20)]
    assert all(trials.count(v) == 4 for v in SCENARIOS["distractors"].variants)


@pytest.mark.parametrize("variant", range(4))
def test_viewpoint_changes_pixels_not_poses(standard, variant) -> None:
    obs, poses, joints, _ = _run(SCENARIOS["viewpoint"].variant(variant))
    assert _same_poses(poses, standard[1], atol=0) and np.array_equal(joints, standard[2])
    assert np.abs(obs.rgb.astype(int) - standard[0].rgb).mean() > 5
    assert not np.array_equal(obs.seg, standard[0].seg)
    np.testing.assert_array_equal(obs.state, standard[0].state)


@pytest.mark.parametrize("variant", range(4))
def test_background_changes_table_colours_only(standard, variant) -> None:
    obs, poses, _, _ = _run(SCENARIOS["background"].variant(variant))
    assert _same_poses(poses, standard[1], atol=0)
    np.testing.assert_array_equal(obs.seg, standard[0].seg)  # same geometry, same camera
    table = obs.seg == CATEGORIES.index("table")
    assert np.abs(obs.rgb[table].astype(int) - standard[0].rgb[table]).mean() > 20
    target = obs.seg == CATEGORIES.index("target")
    np.testing.assert_array_equal(obs.rgb[target], standard[0].rgb[target])


@pytest.mark.parametrize("variant", range(5))
def test_distractors_are_added_off_the_path(standard, variant) -> None:
    pert = SCENARIOS["distractors"].variant(variant)
    obs, poses, _, env = _run(pert)
    assert _same_poses(poses, standard[1], atol=2e-3)
    names = [n for n, r in env.roles.items() if r == "distractor"]
    assert sorted(names) == sorted(pert.distractors)
    assert (obs.seg == DISTRACTOR).sum() > 10
    src, dst = env.object_pos("carrot")[:2], env.object_pos("plate")[:2]
    for name in names:
        p = env.object_pos(name)[:2]
        t = np.clip((p - src) @ (dst - src) / ((dst - src) @ (dst - src)), 0, 1)
        assert np.linalg.norm(p - (src + t * (dst - src))) > 0.05


def test_initial_state_moves_the_arm_not_the_objects(standard) -> None:
    obs, poses, joints, env = _run(SCENARIOS["initial_state"].variant(0))
    assert _same_poses(poses, standard[1], atol=1e-3)
    assert np.linalg.norm(joints - standard[2]) == pytest.approx(0.3, abs=0.04)
    moved = np.linalg.norm(env.ee_pos() - standard[3].ee_pos())
    turned = np.linalg.norm(obs.state[3:6] - standard[0].state[3:6])
    assert moved > 0.005 or turned > 0.1


def test_lighting_noise_and_language(standard) -> None:
    for dim in ("lighting", "sensor_noise"):
        obs, poses, _, _ = _run(level_perturbation(dim, 3))
        assert _same_poses(poses, standard[1], atol=0)
        np.testing.assert_array_equal(obs.seg, standard[0].seg)
        assert np.abs(obs.rgb.astype(int) - standard[0].rgb).mean() > 2
    env = make_env(TASK, Perturbation(instruction=2), seed=SEED, image_size=32)
    assert env.instruction == env.task.instructions[2] != standard[3].instruction
    assert make_env(TASK, Perturbation(instruction="grab the veggie")).instruction == (
        "grab the veggie")
    with pytest.raises(SimError, match="out of range"):
        make_env(TASK, Perturbation(instruction=9))


@pytest.mark.parametrize("dim", LEVEL_DIMENSIONS)
def test_levels_one_to_five_are_valid_and_grow(dim) -> None:
    levels = [level_perturbation(dim, k) for k in range(1, 6)]
    assert len(set(levels)) == 5
    with pytest.raises(SimError, match="level"):
        level_perturbation(dim, 6)


@pytest.mark.parametrize("kwargs, match", [
    ({"camera_azimuth": float("nan")}, "camera_azimuth"),
    ({"camera_elevation": -40.0}, "inside or below the table"),
    ({"camera_distance": 0.1}, "camera_distance"),
    ({"distractor_count": -1}, "distractor_count"),
    ({"distractors": ("red_cube", "red_cube")}, "repeat"),
    ({"distractors": ("unicorn",)}, "unknown distractor"),
    ({"tablecloth": "plaid"}, "unknown tablecloth"),
    ({"noise_std": -1.0}, "noise_std"),
    ({"home_offset": float("inf")}, "home_offset"),
    ({"light_color": (1.0, 2.0, 1.0)}, "light_color"),
    ({"instruction": -1}, "instruction"),
])
def test_invalid_perturbations_raise(kwargs, match) -> None:
    with pytest.raises(SimError, match=match):
        Perturbation(**kwargs)


def test_unknown_scenario_and_tablecloth_count() -> None:
    with pytest.raises(SimError, match="unknown scenario"):
        make_env(TASK, "foggy")
    with pytest.raises(SimError, match="trial"):
        SCENARIOS["viewpoint"].variant(-1)
    assert len(TABLECLOTHS) >= 4


def test_one_table_of_ranges_drives_the_validator_the_sweeps_and_the_sliders():
    """DIMENSIONS is the one table: each range's ends are accepted and just beyond is refused
    by Perturbation, every dotted name sweeps, and the page's sliders span the same ranges."""
    for d in DIMENSIONS:
        for end in (d.low, d.high):
            value = d.kind(end)
            if d.field == "camera_elevation" and end == d.low:
                continue  # the lowest elevations put the camera under the table (named apart)
            Perturbation(**{d.field: value})
        for beyond in (d.low - 1, d.high + 1):
            with pytest.raises(TapError):
                Perturbation(**{d.field: d.kind(beyond)})
        assert SWEEP_DIMENSIONS[d.dotted] == (d.field, d.kind)
        assert parse_sweep(f"{d.dotted}={d.kind(d.high)}")
    page = Path(__file__).resolve().parents[2] / "pages" / "perturbation.py"
    tree = ast.parse(page.read_text())
    numbers = [n for n in ast.walk(tree) if isinstance(n, ast.Dict)
               and any(isinstance(k, ast.Constant) and str(k.value).startswith("pt_camera")
                       for k in n.keys)]
    assert numbers == []  # no second table of slider ranges on the page
