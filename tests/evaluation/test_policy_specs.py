"""Evaluation runs any policy named by a `KIND:PATH` spec, not only native checkpoints."""

from __future__ import annotations

import numpy as np
import pytest

from tap_core.errors import ConfigError
from tap_core.evaluation.rollout import make_agent, rollout
from tap_core.policies.tiny import write_tiny_qwen
from tap_core.sim import make_env
from tap_core.workspace import FIXTURES

PUMPKIN = "push_pumpkin_left"


def test_a_user_callable_acts_in_the_sim():
    env = make_env(PUMPKIN, seed=3)
    result = rollout(env, make_agent("callable:tests.evaluation.user_policy:load@0.01"), 3)
    assert result.actions.shape == (env.max_steps, 7)
    assert np.all(result.actions[:, 0] == np.float32(0.01))
    assert result.trace.ee_pos[-1, 0] > result.trace.ee_pos[0, 0] + 0.05  # it moved along +x


def test_the_tiny_qwen_fast_vla_acts_in_the_sim(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    folder = write_tiny_qwen(tmp_path / "tap-tiny")
    env = make_env(PUMPKIN, seed=3)
    result = rollout(env, make_agent(f"qwen_fast:{folder}"), 3)
    assert result.actions.shape == (env.max_steps, 7)
    assert np.isfinite(result.actions).all()
    assert np.all((result.actions[:, 6] >= 0) & (result.actions[:, 6] <= 1))


def test_a_stage1_policy_is_refused_with_what_is_allowed():
    with pytest.raises(ConfigError, match="only Stage 2 / behaviour-cloning"):
        make_agent(f"tap:{FIXTURES / 'checkpoints' / 'stage1.safetensors'}")


def test_tap_evaluate_runs_a_vla_and_a_user_policy_end_to_end(tmp_path, monkeypatch, capsys):
    from tap_core.cli import main
    from tap_core.store import LabelStore

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    folder = write_tiny_qwen(tmp_path / "tap-tiny")
    url = f"sqlite:///{tmp_path / 'results.db'}"
    argv = ["evaluate", "--checkpoint", f"vla=qwen_fast:{folder}",
            "callable:tests.evaluation.user_policy:load@0.01", "--tasks", PUMPKIN,
            "--trials", "1", "--workers", "1", "--store", url, "--keep-videos", "none"]
    assert main(argv) == 0, capsys.readouterr().err
    rows = LabelStore(url).results()
    assert sorted(rows.model) == ["load", "vla"]
    assert set(rows.checkpoint) == {f"qwen_fast:{folder}",
                                    "callable:tests.evaluation.user_policy:load@0.01"}


def test_tap_evaluate_refuses_an_unknown_kind_and_a_missing_folder(tmp_path, capsys):
    from tap_core.cli import main

    assert main(["evaluate", "--checkpoint", "x=nope:/a", "--tasks", PUMPKIN]) == 2
    assert "unknown policy kind 'nope'" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", f"qwen_fast:{tmp_path}/missing",
                 "--tasks", PUMPKIN]) == 2
    assert "nothing at" in capsys.readouterr().err


def test_the_perturbation_page_lists_vla_folders_of_the_workspace(tmp_path, monkeypatch):
    from tap_core.evaluation.live import model_names, policy_choices

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    write_tiny_qwen(tmp_path / "models" / "tap-tiny")
    choices, _, _ = policy_choices(tmp_path)
    assert choices["models/tap-tiny"] == f"qwen_fast:{tmp_path / 'models' / 'tap-tiny'}"
    assert model_names(["models/tap-tiny"]) == ["tap-tiny"]
    agent = make_agent(choices["models/tap-tiny"])  # what a side-by-side run acts with
    assert agent.policy.conditioning >= {"instruction"}


def test_a_side_by_side_run_of_the_vla_stores_it_with_grad_cam(tmp_path, monkeypatch):
    from tap_core.evaluation.live import run_policies
    from tap_core.sim import Perturbation

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    folder = write_tiny_qwen(tmp_path / "models" / "tap-tiny")
    runs = run_policies(PUMPKIN, 3, Perturbation(), {"vla": f"qwen_fast:{folder}"},
                        store_url=f"sqlite:///{tmp_path / 'results.db'}")
    (run,) = runs
    assert run.rollout.actions.shape[1] == 7 and run.episode_id >= 1
    assert run.maps is not None and run.maps.shape[0] == len(run.rollout.actions)
    assert (run.maps >= 0).all()


def _orphan(pid_file: str) -> None:
    """Fork a worker that watches its parent, then die: the worker is orphaned."""
    import os
    import time

    from tap_core.evaluation.rollout import exit_with_parent

    child = os.fork()
    if child == 0:
        exit_with_parent(poll_s=0.05)
        with open(pid_file, "w") as f:
            f.write(str(os.getpid()))
        time.sleep(60)
        os._exit(0)
    time.sleep(0.5)
    os._exit(0)


def test_an_evaluation_worker_exits_when_its_parent_dies(tmp_path):
    import multiprocessing as mp
    import time
    from pathlib import Path

    pid_file = tmp_path / "pid"
    proc = mp.get_context("fork").Process(target=_orphan, args=(str(pid_file),))
    proc.start()
    proc.join(10)
    pid = int(pid_file.read_text())

    def alive() -> bool:
        status = Path(f"/proc/{pid}/status")
        try:
            return "State:\tZ" not in status.read_text()
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 10
    while alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive()


def test_a_worker_forked_from_a_watching_process_watches_its_own_parent(tmp_path):
    """A process that already watches its parent forks a worker: the worker inherits the
    module's flag but not the thread, and must still exit when its own parent dies."""
    import multiprocessing as mp
    import time
    from pathlib import Path

    def watching_then_orphan(pid_file: str) -> None:
        from tap_core.evaluation.rollout import exit_with_parent

        exit_with_parent(poll_s=0.05)  # this process watches its parent (pytest) ...
        _orphan(pid_file)  # ... and forks a worker, then dies

    pid_file = tmp_path / "pid"
    proc = mp.get_context("fork").Process(target=watching_then_orphan, args=(str(pid_file),))
    proc.start()
    proc.join(10)
    pid = int(pid_file.read_text())
    deadline = time.monotonic() + 10
    status = Path(f"/proc/{pid}/status")
    while status.exists() and "State:\tZ" not in status.read_text() \
            and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not status.exists() or "State:\tZ" in status.read_text()
