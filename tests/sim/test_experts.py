"""Scripted experts finish every task on a few seeds, within the step limit."""

from __future__ import annotations

import numpy as np
import pytest

from tap_core.bench import BenchOptions
from tap_core.bench.sim import bench
from tap_core.cli.expert_eval import main
from tap_core.errors import ConfigError
from tap_core.sim import TASKS, make_env, make_expert
from tap_core.sim.expert_eval import evaluate_expert


@pytest.mark.parametrize("task", sorted(TASKS))
def test_expert_succeeds_on_a_few_seeds(task: str) -> None:
    result = evaluate_expert(task, episodes=2, first_seed=100)
    assert result.success == 1.0 and result.partial == 1.0
    assert result.mean_steps_to_success < 0.6 * TASKS[task].max_steps


def test_expert_is_deterministic_and_noise_is_seeded() -> None:
    env = make_env("put_carrot_on_plate", seed=0, image_size=32, render_seg=False)
    runs = []
    for noise, seed in ((0.0, 0), (0.0, 1), (0.5, 0), (0.5, 0), (0.5, 1)):
        obs = env.reset(seed=3)
        expert = make_expert(env, noise=noise, seed=seed)
        runs.append(np.stack([expert.act(obs) for _ in range(1)] +
                             [expert.act(env.step(np.zeros(7))[0]) for _ in range(3)]))
    assert np.array_equal(runs[0], runs[1])  # no noise: the seed does not matter
    assert np.array_equal(runs[2], runs[3]) and not np.array_equal(runs[2], runs[4])
    assert not np.array_equal(runs[0], runs[2])
    with pytest.raises(ConfigError, match="noise"):
        make_expert(env, noise=-1.0)


def test_expert_eval_cli_and_bench_entry_points(capsys) -> None:
    assert main(["--episodes", "1", "--tasks", "lift_block"]) == 0
    line = [row for row in capsys.readouterr().out.splitlines() if row.startswith("lift_block")]
    assert line and float(line[0].split()[1]) == 1.0
    figures = bench(BenchOptions(quick=True))
    assert set(figures) == {"sim.transitions_per_s", "sim.transitions_per_cpu_s",
                            "sim.physics_steps_per_s", "sim.render_fps",
                            "sim.transitions_bound_per_s", "sim.jitter_physics_ratio"}
    assert all(v > 0 for v in figures.values())
    # the bound combines physics and rendering, so it exceeds neither alone
    assert figures["sim.transitions_bound_per_s"] < figures["sim.render_fps"]
    # sim.jitter_physics_ratio is a ratio of two timings: a figure for the bench, not a test (a
    # CI run beside the cluster tests measured 0.11), so it is only checked to be positive above
