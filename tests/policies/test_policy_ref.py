"""`PolicyRef`: every way a policy is named parses into one shape, prints back as written, and
the trust rule holds: code only with the opt-in, paths only inside their roots."""

from __future__ import annotations

import hashlib
import sys

import pytest

from tap_core.errors import ConfigError
from tap_core.policies.spec import ALLOW_CODE_ENV, EXPERT, PolicyRef


@pytest.mark.parametrize("text,kind,path,options,spec", [
    ("expert", "expert", "", {}, False),
    ("runs/stage2/final", "tap", "runs/stage2/final", {}, False),
    ("C:/runs/final.safetensors", "tap", "C:/runs/final.safetensors", {}, False),  # a drive
    ("tap:a/b?name=x", "tap", "a/b", {"name": "x"}, True),
    ("qwen_fast:/m/tap?fast=/m/f&device=cpu", "qwen_fast", "/m/tap",
     {"fast": "/m/f", "device": "cpu"}, True),
    ("callable:pkg.mod:load@/w", "callable", "pkg.mod:load@/w", {}, True),
    ("my-kind:x", "my-kind", "x", {}, True),
])
def test_every_reference_parses_and_prints_back(text, kind, path, options, spec):
    ref = PolicyRef.parse(text)
    assert (ref.kind, ref.path, ref.options, ref.spec) == (kind, path, options, spec)
    assert str(ref) == text and PolicyRef.parse(str(ref)) == ref
    assert PolicyRef.is_spec(text) == spec


@pytest.mark.parametrize("bad", ["", "   ", None, 3, "tap:", "tap:?x=1", "tap:a?novalue",
                                 "x" * 5000])
def test_a_bad_reference_is_a_named_error(bad):
    with pytest.raises(ConfigError, match="policy"):
        PolicyRef.parse(bad)


def test_the_default_name_and_the_native_file():
    assert PolicyRef.parse("callable:pkg.mod:load@/w").target == "load"
    assert str(PolicyRef.parse("tap:runs/x").native_file) == "runs/x.safetensors"
    assert PolicyRef.parse("qwen_fast:/m").native_file is None
    assert PolicyRef.parse(EXPERT).is_expert and PolicyRef.parse(EXPERT).fingerprint() == EXPERT


def test_code_needs_the_servers_opt_in(monkeypatch, tmp_path):
    ref = PolicyRef.parse(f"callable:os:system@touch {tmp_path / 'pwned'}")
    monkeypatch.delenv(ALLOW_CODE_ENV, raising=False)
    with pytest.raises(ConfigError, match=f"{ALLOW_CODE_ENV}=1"):
        ref.check_trusted()
    with pytest.raises(ConfigError, match=f"{ALLOW_CODE_ENV}=1"):
        PolicyRef.untrusted(str(ref), [tmp_path])
    assert not (tmp_path / "pwned").exists() and "os" in sys.modules  # refused before import
    assert ref.check_trusted(allow_code=True) is ref
    monkeypatch.setenv(ALLOW_CODE_ENV, "1")
    assert PolicyRef.untrusted(str(ref), [tmp_path]) == ref  # a module name is not resolved


def test_paths_resolve_only_inside_their_roots(tmp_path):
    root, outside = tmp_path / "ws", tmp_path / "elsewhere"
    (root / "checkpoints").mkdir(parents=True)
    outside.mkdir()
    (root / "checkpoints" / "a.safetensors").write_bytes(b"weights")
    (outside / "b.safetensors").write_bytes(b"secret")
    (root / "checkpoints" / "link.safetensors").symlink_to(outside / "b.safetensors")
    (root / "models" / "vla").mkdir(parents=True)
    inside = PolicyRef.parse("checkpoints/a").resolve([root])
    assert inside.path == str(root / "checkpoints" / "a.safetensors")
    assert PolicyRef.parse("tap:checkpoints/a").resolve([root]).path == inside.path
    assert PolicyRef.parse("qwen_fast:models/vla").resolve([root]).path == str(root / "models/vla")
    for escape in (str(outside / "b.safetensors"), "../elsewhere/b", "checkpoints/link",
                   "tap:../elsewhere/b.safetensors", "qwen_fast:..", "checkpoints/none"):
        with pytest.raises(ConfigError, match="missing from .* or lies outside it"):
            PolicyRef.parse(escape).resolve([root])


def test_an_option_that_names_a_file_is_confined_like_the_path(tmp_path):
    root, outside = tmp_path / "ws", tmp_path / "elsewhere"
    (root / "models" / "vla").mkdir(parents=True)
    (root / "models" / "fast").mkdir()
    (outside / "fast").mkdir(parents=True)
    (root / "models" / "out").symlink_to(outside / "fast")
    ref = PolicyRef.parse("qwen_fast:models/vla?fast=models/fast&device=cpu").resolve([root])
    assert ref.options == {"fast": str(root / "models" / "fast"), "device": "cpu"}
    for escape in (str(outside / "fast"), "../elsewhere/fast", "../../..", "models/out",
                   "models/none"):
        with pytest.raises(ConfigError, match=r"option fast=.* missing from .* lies outside it"):
            PolicyRef.untrusted(f"qwen_fast:models/vla?fast={escape}", [root])


@pytest.mark.parametrize("bad", ["tap:a\x00b", "a/\x00", "qwen_fast:m?fast=f\x00",
                                 "tap:" + "x" * 300, "x" * 300 + "/final",
                                 "qwen_fast:m?fast=" + "y" * 300])
def test_a_path_no_file_system_holds_is_a_named_error(bad, tmp_path):
    with pytest.raises(ConfigError, match="NUL|longer than 255"):
        PolicyRef.untrusted(bad, [tmp_path])


def test_the_fingerprint_hashes_what_decides_the_outcome(tmp_path):
    weights = tmp_path / "a.safetensors"
    weights.write_bytes(b"weights")
    digest = hashlib.sha256(b"weights").hexdigest()[:16]
    assert PolicyRef.parse(str(tmp_path / "a")).fingerprint() == digest
    assert PolicyRef.parse(f"tap:{tmp_path / 'a'}").fingerprint() == digest
    folder = tmp_path / "vla"
    (folder / "fast").mkdir(parents=True)
    (folder / "config.json").write_text("{}")
    ref = PolicyRef.parse(f"qwen_fast:{folder}")
    before = ref.fingerprint()
    (folder / "fast" / "tokenizer.json").write_text("{}")
    assert ref.fingerprint() != before
    before = ref.fingerprint()
    (folder / "notes.bin").write_bytes(b"x")  # not a model file: the fingerprint ignores it
    (folder / "deep" / "er").mkdir(parents=True)
    (folder / "deep" / "er" / "w.safetensors").write_bytes(b"x")
    assert ref.fingerprint() == before
    assert [f.name for f in ref.files()] == ["config.json", "tokenizer.json"]
    with pytest.raises(ConfigError, match="not a model folder"):
        PolicyRef.parse(f"qwen_fast:{tmp_path / 'vla' / 'deep'}").fingerprint()
