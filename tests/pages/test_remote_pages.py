"""Served policies on the pages: a `remote:` spec outside the starter's allowlist is refused
by name, and a served policy runs beside a checkpoint on the Perturbation page."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tap_core.checkpoint import load
from tap_core.policies import NativePolicy
from tap_core.policies.serve import serving
from tap_core.store import LabelStore
from tests.conftest import run_app
from tests.pages.test_perturbation_page import PAGE as PERTURBATION
from tests.pages.test_perturbation_page import TASK, errors, workspace

ATTENTION = str(Path(__file__).resolve().parents[2] / "pages" / "attention.py")
OWN = "your own policy (a KIND:PATH spec)..."
REFUSED = "is not a policy server this workbench may reach"


def own_spec(at, side: str, spec: str):
    at.selectbox(key=f"pt_policy_{side}").set_value(OWN).run()
    at.text_input(key=f"pt_spec_{side}").input(spec).run()
    return at


def test_a_server_off_the_allowlist_is_refused_by_name_on_both_pages(monkeypatch, tmp_path):
    monkeypatch.delenv("TAP_REMOTE_ALLOW", raising=False)
    root = workspace(tmp_path / "ws", checkpoints=True)
    at = run_app(monkeypatch, PERTURBATION, root)
    at.selectbox(key="pt_task").set_value(TASK).run()
    own_spec(at, "a", "remote:ws://10.0.0.5:8000")
    assert any(REFUSED in e for e in errors(at)), errors(at)
    assert any("TAP_REMOTE_ALLOW" in e for e in errors(at))
    at = run_app(monkeypatch, ATTENTION, root)
    at.text_input(key="own_policy_spec").input("remote:ws://gpu-box:8000").run()
    assert not at.exception
    assert any(REFUSED in e.value for e in at.error), [e.value for e in at.error]


@pytest.mark.slow
def test_a_served_policy_runs_beside_a_checkpoint_from_the_same_state(monkeypatch, tmp_path):
    """The served Stage 2 beside the same checkpoint in process: one perturbed start, the same
    actions step for step, Grad-CAM from the server, and a failure of either in the queue."""
    root = workspace(tmp_path / "ws", checkpoints=True)
    served = NativePolicy(load(root / "checkpoints" / "stage2.safetensors"))
    with serving(served) as url:
        at = run_app(monkeypatch, PERTURBATION, root)
        at.selectbox(key="pt_task").set_value(TASK).run()
        own_spec(at, "a", f"remote:{url}?name=served")
        at.selectbox(key="pt_policy_b").set_value("checkpoints/stage2.safetensors").run()
        at.slider(key="pt_camera_azimuth").set_value(10.0).run()
        assert errors(at) == []
        at.button(key="pt_run").click().run(timeout=600)
        assert errors(at) == []
    _, runs = at.session_state["pt_runs"]
    assert [r.name for r in runs] == ["served", "stage2"]
    np.testing.assert_array_equal(runs[0].rollout.frames[0], runs[1].rollout.frames[0])
    np.testing.assert_array_equal(runs[0].rollout.actions, runs[1].rollout.actions)
    assert runs[0].maps is not None and runs[0].maps.shape == runs[1].maps.shape
    store = LabelStore(f"sqlite:///{root / 'results.db'}")
    failed = {e["model"] for e in store.episodes(failures_only=True)}
    store.close()
    assert failed == {r.name for r in runs if not r.rollout.success}
