"""The Perturbation page's "Steer a feature" panel on policies other than native checkpoints,
under AppTest: a workspace's `qwen_fast:` folder finds its `hidden` dictionary (matched by the
folder, its name on the page is another), and a served policy's `served` dictionary is named
with why it is not steered, in one line, nothing to run."""

from __future__ import annotations

from pathlib import Path

import pytest

from tap_core.features.pipeline import Recipe, train_models
from tap_core.policies import NativePolicy
from tap_core.policies.serve import serving
from tap_core.policies.tiny import write_tiny_qwen
from tap_core.workspace import mark_seeded
from tests.conftest import run_app
from tests.evaluation.test_robustness import tiny_checkpoint
from tests.features.test_pipeline import episode

PAGE = str(Path(__file__).resolve().parents[2] / "pages" / "perturbation.py")
OWN = "your own policy (a KIND:PATH spec)..."


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """(a workspace with a tiny Qwen folder and the dictionaries of it and of a served native
    policy, the served policy's spec); the server is up for the module."""
    root = tmp_path_factory.mktemp("ws")
    mark_seeded(root)
    vla = write_tiny_qwen(root / "models" / "tap-tiny", seed=0)
    native = NativePolicy.from_checkpoint(tiny_checkpoint(root / "srv" / "bc", seed=2))
    recipe = Recipe(ks=(8,), expansion=2, steps=40, max_rows=2000)
    with serving(native) as url:
        served = f"remote:{url}?name=srv"
        train_models({"vla_dict": f"qwen_fast:{vla}", "srv": served},
                     [episode(i, steps=4) for i in range(4)], root / "features", recipe,
                     progress=False)
        yield root, served


def test_a_qwen_folder_and_a_served_policy_in_the_steering_panel(monkeypatch, workspace):
    root, served = workspace
    at = run_app(monkeypatch, PAGE, root)
    at.selectbox(key="pt_task").set_value("lift_block").run()
    at.selectbox(key="pt_policy_a").set_value("models/tap-tiny").run()
    at.selectbox(key="pt_policy_b").set_value(OWN).run()
    at.text_input(key="pt_spec_b").set_value(served).run()
    assert not at.exception and [e.value for e in at.error] == []
    steer = at.selectbox(key="pt_steer_policy")
    steer.set_value(steer.options[0]).run()
    assert any("the dictionaries of vla_dict" in c.value for c in at.caption)
    assert at.selectbox(key="pt_steer_layer:vla_dict").options == ["hidden"]
    assert not [i.value for i in at.info if i.value.startswith("No steering")]
    assert at.button(key="pt_steer_run")  # the panel offers the run
    steer.set_value(steer.options[1]).run()
    assert not at.exception
    assert any("the dictionaries of srv" in c.value for c in at.caption)
    (note,) = [i.value for i in at.info if i.value.startswith("No steering")]
    assert "its weights are in another process" in note and "\n" not in note
    assert not [b for b in at.button if b.key == "pt_steer_run"]  # nothing to run
