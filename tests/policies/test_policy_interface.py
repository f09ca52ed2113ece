"""The Policy protocol, specs, the registry (decorator and entry points), discover, and the
native and callable adapters."""

from __future__ import annotations

import json
import shutil
import sys
import textwrap
from importlib.metadata import EntryPoint
from pathlib import Path

import numpy as np
import pytest
import torch

from tap_core.checkpoint import load
from tap_core.errors import CheckpointError, ConfigError, TapError
from tap_core.model import frames_to_tensor
from tap_core.policies import (
    EITHER,
    INSTRUCTION,
    KINDS,
    NEXT_OBS,
    AttributionUnavailable,
    CallablePolicy,
    NativePolicy,
    Policy,
    PolicyInputError,
    PolicyRef,
    discover,
    kinds,
    load_policy,
    register_kind,
)
from tap_core.policies import base as policy_base

FIXTURES = Path(__file__).resolve().parents[2] / "fixtures"
CKPT = FIXTURES / "checkpoints"


def frames(n: int = 2, size: int = 128, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


# ----------------------------------------------------------------------------- specs
def test_a_spec_parses_into_kind_path_and_options():
    spec = PolicyRef.parse("qwen_fast:/models/tap-3b?fast=/models/fast&unnorm_key=bridge_orig")
    assert (spec.kind, spec.path) == ("qwen_fast", "/models/tap-3b")
    assert spec.options == {"fast": "/models/fast", "unnorm_key": "bridge_orig"}
    assert PolicyRef.parse("callable:my_pkg.mod:load@/w").path == "my_pkg.mod:load@/w"
    assert str(PolicyRef.parse("tap:a/b?name=x")) == "tap:a/b?name=x"


@pytest.mark.parametrize("bad", ["", "runs/stage2/final.safetensors", ":path", "tap:", "tap:?x=1",
                                 "tap:a?novalue"])
def test_bad_specs_say_what_is_allowed(bad):
    with pytest.raises(ConfigError, match="KIND:PATH"):
        load_policy(bad)


def test_unknown_kind_lists_the_kinds():
    with pytest.raises(ConfigError, match=r"unknown policy kind 'nope'.*callable.*qwen_fast.*tap"):
        load_policy("nope:/x")
    assert {"tap", "callable", "qwen_fast"} <= set(kinds())


def test_unknown_option_is_a_config_error():
    with pytest.raises(ConfigError, match="does not take these options"):
        load_policy(f"tap:{CKPT / 'stage1.safetensors'}?colour=red")


def test_missing_checkpoint_is_a_checkpoint_error(tmp_path):
    with pytest.raises(CheckpointError):
        load_policy(f"tap:{tmp_path / 'none.safetensors'}")


def test_root_resolves_inside_and_refuses_outside():
    policy = load_policy("tap:checkpoints/stage2", root=FIXTURES)
    assert isinstance(policy, NativePolicy) and policy.conditioning == INSTRUCTION
    with pytest.raises(ConfigError, match="or lies outside it"):
        load_policy("tap:../README.md", root=FIXTURES)


# ----------------------------------------------------------------------------- native
def test_native_round_trip_matches_tap_policy():
    policy = load_policy(f"tap:{CKPT / 'stage1.safetensors'}")
    assert isinstance(policy, Policy) and isinstance(policy, NativePolicy)
    assert policy.conditioning == NEXT_OBS and policy.input_size == (128, 128)
    assert policy.name == "stage1"
    rgb, nxt = frames(3), frames(3, seed=1)
    actions = policy.predict(rgb, next_obs=nxt)
    raw = load(CKPT / "stage1.safetensors")
    with torch.no_grad():
        want = raw.predict(frames_to_tensor(rgb), next_obs=frames_to_tensor(nxt)).numpy()
    assert actions.shape == (3, 7) and actions.dtype == np.float32
    np.testing.assert_allclose(actions, want, rtol=1e-5, atol=1e-6)
    # one frame (H, W, 3) is a batch of one; a torch uint8 tensor works as well
    one = policy.predict(torch.from_numpy(rgb[0]), next_obs=nxt[0])
    np.testing.assert_allclose(one, want[:1], rtol=1e-5, atol=1e-6)


def test_native_stage2_reads_instructions():
    policy = NativePolicy.from_checkpoint(CKPT / "stage2.safetensors")
    out = policy.predict(frames(2), instruction="put the carrot on the plate")
    assert out.shape == (2, 7) and np.isfinite(out).all()
    assert NativePolicy(load(CKPT / "stage2.safetensors")).conditioning == INSTRUCTION


@pytest.mark.parametrize("call, match", [
    (lambda p: p.predict(frames(1)), "exactly one goal"),
    (lambda p: p.predict(frames(1), next_obs=frames(1), instruction=["x"]), "exactly one goal"),
    (lambda p: p.predict(frames(1), instruction=["put it"]), "not instruction"),
    (lambda p: p.predict(frames(1, 64), next_obs=frames(1, 64)), "takes 128x128"),
    (lambda p: p.predict(frames(1).astype(np.float32), next_obs=frames(1)), "uint8"),
    (lambda p: p.predict(frames(2), next_obs=frames(1)), "next_obs"),
])
def test_native_bad_input_is_a_policy_input_error(call, match):
    policy = load_policy(f"tap:{CKPT / 'stage1'}")
    with pytest.raises(PolicyInputError, match=match):
        call(policy)


def test_native_rejects_non_tap_objects():
    with pytest.raises(ConfigError):
        NativePolicy(torch.nn.Linear(2, 2))


# ----------------------------------------------------------------------------- callable
USER_MODULE = '''
import numpy as np
from tap_core.policies.native import NativePolicy
from tap_core.checkpoint import load

SEEN = {}

def make(path=None):
    SEEN["path"] = path
    def act(rgb, instruction=None, next_obs=None):
        SEEN["instruction"] = instruction
        return np.full((len(rgb), 7), rgb.mean() / 255.0)
    return act

def native(path):
    return NativePolicy.from_checkpoint(path)

def broken():
    return 42

class Ready:
    name = "ready"
    conditioning = frozenset({"instruction"})
    input_size = None
    def predict(self, rgb, *, instruction=None, next_obs=None):
        return np.zeros((len(rgb), 7), np.float32)
    def attribution(self, layer=None):
        raise NotImplementedError

READY = Ready()
'''


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    name = "tap_user_policy_mod"
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(USER_MODULE))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield name
    sys.modules.pop(name, None)


def test_callable_wraps_a_plain_function(user_module):
    policy = load_policy(f"callable:{user_module}:make@/weights?size=32x32&"
                         "conditioning=instruction&name=mine")
    assert isinstance(policy, CallablePolicy) and isinstance(policy, Policy)
    assert policy.name == "mine" and policy.input_size == (32, 32)
    assert policy.conditioning == INSTRUCTION
    out = policy.predict(frames(2, 32), instruction="go")
    assert out.shape == (2, 7)
    seen = sys.modules[user_module].SEEN
    assert seen == {"path": "/weights", "instruction": ["go", "go"]}
    with pytest.raises(AttributionUnavailable, match="names no layer"):
        policy.attribution()
    with pytest.raises(PolicyInputError, match="takes 32x32"):
        policy.predict(frames(1, 16), instruction="go")
    assert load_policy(f"callable:{user_module}:make").conditioning == EITHER


def test_callable_passes_policies_through(user_module):
    native = load_policy(f"callable:{user_module}:native@{CKPT / 'stage1.safetensors'}")
    assert isinstance(native, NativePolicy)
    ready = load_policy(f"callable:{user_module}:READY")
    assert ready is sys.modules[user_module].READY


@pytest.mark.parametrize("target, match", [
    ("no_such_module_xyz:make", "cannot import"),
    ("{mod}:missing", "has no attribute"),
    ("{mod}", "MODULE:ATTR"),
    ("{mod}:broken", "neither a Policy nor a callable"),
    ("{mod}:native", "could not be called"),
    ("{mod}:make?conditioning=goal", "conditioning"),
    ("{mod}:make?size=big", "HxW"),
])
def test_a_callable_spec_that_cannot_be_loaded_is_refused_with_its_reason(user_module, target, match):
    with pytest.raises(ConfigError, match=match):
        load_policy("callable:" + target.format(mod=user_module))


def test_callable_bad_output_shape():
    policy = CallablePolicy(lambda rgb, **kw: np.zeros((len(rgb), 6)))
    with pytest.raises(PolicyInputError, match="expected"):
        policy.predict(frames(1), instruction="x")


# ----------------------------------------------------------------------------- registry
def test_register_kind_decorator():
    @register_kind("unit_test_kind")
    def _load(path, **options):
        return CallablePolicy(lambda rgb, **kw: np.zeros((len(rgb), 7)), name=path)

    try:
        assert load_policy("unit_test_kind:hello").name == "hello"
    finally:
        KINDS.pop("unit_test_kind")
    with pytest.raises(ConfigError):
        register_kind("bad kind!")


def test_entry_point_kind(user_module, monkeypatch, tmp_path):
    (tmp_path / "tap_ep_loader_mod.py").write_text(textwrap.dedent('''
        import numpy as np
        from tap_core.policies import CallablePolicy
        def load(path, **options):
            return CallablePolicy(lambda rgb, **kw: np.ones((len(rgb), 7)), name="ep:" + path)
        def not_a_policy(path, **options):
            return object()
    '''))
    eps = [EntryPoint("ep_kind", "tap_ep_loader_mod:load", policy_base.ENTRY_POINT_GROUP),
           EntryPoint("ep_bad", "tap_ep_loader_mod:not_a_policy", policy_base.ENTRY_POINT_GROUP),
           EntryPoint("ep_gone", "no_such_mod_q:load", policy_base.ENTRY_POINT_GROUP)]
    monkeypatch.setattr(policy_base, "entry_points",
                        lambda group: [e for e in eps if e.group == group])
    try:
        assert "ep_kind" in kinds()
        policy = load_policy("ep_kind:somewhere")
        assert policy.name == "ep:somewhere"
        np.testing.assert_array_equal(policy.predict(frames(1), instruction="x"), np.ones((1, 7)))
        with pytest.raises(ConfigError, match="not a tap_core.policies.Policy"):
            load_policy("ep_bad:x")
        with pytest.raises(ConfigError, match="failed to import"):
            load_policy("ep_gone:x")
    finally:
        sys.modules.pop("tap_ep_loader_mod", None)


# ----------------------------------------------------------------------------- discover
def test_discover_lists_native_and_qwen_folders(tmp_path):
    ws = tmp_path / "ws"
    (ws / "checkpoints").mkdir(parents=True)
    for name in ("stage1", "stage2"):
        for ext in (".safetensors", ".json"):
            shutil.copy(CKPT / f"{name}{ext}", ws / "checkpoints" / f"{name}{ext}")
    (ws / "checkpoints" / "orphan.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}")
    vla = ws / "models" / "tap-3b"
    vla.mkdir(parents=True)
    (vla / "config.json").write_text(json.dumps({"model_type": "qwen2_5_vl"}))
    (vla / "norm_stats.json").write_text("{}")
    (vla / "model-00001-of-00002.safetensors").write_bytes(b"")
    other = ws / "models" / "llama"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"model_type": "llama"}))
    (other / "norm_stats.json").write_text("{}")
    found = discover(ws)
    assert found == [("checkpoints/stage1", "tap:checkpoints/stage1.safetensors"),
                     ("checkpoints/stage2", "tap:checkpoints/stage2.safetensors"),
                     ("models/tap-3b", "qwen_fast:models/tap-3b")]
    policy = load_policy(found[0][1], root=ws)
    assert policy.conditioning == NEXT_OBS
    with pytest.raises(ConfigError):
        discover(tmp_path / "missing")


def test_errors_are_tap_errors():
    assert issubclass(PolicyInputError, TapError) and issubclass(AttributionUnavailable, TapError)
