"""Property tests of the imported files: a fuzzed LeRobot info.json or checkpoint sidecar either
loads or raises the project's own TapError (never a foreign exception), and a dataset never
reads a file outside its folder."""

from __future__ import annotations

import builtins
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from tap_core import checkpoint
from tap_core.data.episode import Episode, read_episode
from tap_core.data.lerobot import export_lerobot, import_lerobot, read_lerobot_info
from tap_core.errors import TapError
from tap_core.model import TapConfig, TapPolicy

_json = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12), st.floats(),
              st.text(max_size=40)),
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.text(max_size=12), inner, max_size=4)),
    max_leaves=20)
_template = st.one_of(
    st.text(max_size=40),
    st.sampled_from(["/etc/{chunk_index}", "../../{file_index}", "{episode_index.__class__}",
                     "{chunk_index[0]}", "{video_key!r}", "data/{chunk_index:03d}.parquet",
                     "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
                     "{x}", "{", "}", "{chunk_index:>99999}"]))
FIELDS = ("fps", "features", "data_path", "video_path", "codebase_version", "total_tasks")


def _episodes() -> list[Episode]:
    rng = np.random.default_rng(0)
    return [Episode(frames=rng.integers(0, 255, (4, 32, 32, 3), dtype=np.uint8),
                    actions=rng.normal(size=(3, 7)).astype(np.float32),
                    states=np.zeros((4, 13), np.float32), instruction="push", task="t",
                    source="expert", control_hz=5.0) for _ in range(2)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return export_lerobot(_episodes(), tmp_path_factory.mktemp("lr") / "ds")


class _Reads:
    """Every file opened while active, to check none lies outside the dataset."""

    def __init__(self, monkeypatch):
        self.paths: list[Path] = []
        real = builtins.open

        def spy(file, *a, **k):
            if isinstance(file, (str, Path)):
                self.paths.append(Path(file).resolve())
            return real(file, *a, **k)

        monkeypatch.setattr(builtins, "open", spy)


_REFERENCE: dict[Path, list] = {}


def reference(dataset: Path) -> list:
    """The dataset's episodes as an untouched info.json imports them (once): the exported
    episodes themselves, step for step (a round trip)."""
    if dataset not in _REFERENCE:
        out = dataset.parent / "reference"
        got = [read_episode(p) for p in import_lerobot(dataset, out)]
        want = _episodes()
        assert len(got) == len(want) == 2
        for g, w in zip(got, want, strict=True):
            assert (g.num_steps, g.instruction, g.control_hz) == (w.num_steps, w.instruction,
                                                                  w.control_hz)
            assert np.asarray(g.frames).shape == w.frames.shape
            np.testing.assert_array_equal(g.actions, w.actions)
        _REFERENCE[dataset] = got
    return _REFERENCE[dataset]


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(changes=st.dictionaries(st.sampled_from(FIELDS), st.one_of(_json, _template),
                               max_size=3))
@example(changes={})  # the untouched info.json: it must import, as the exported episodes
@example(changes={"codebase_version": "v3.0"})
def test_a_fuzzed_info_json_imports_or_raises_tap_error(dataset, tmp_path_factory, changes):
    root = tmp_path_factory.mktemp("fz") / "ds"
    shutil.copytree(dataset, root)
    info = json.loads((root / "meta/info.json").read_text())
    info.update(changes)
    (root / "meta/info.json").write_text(json.dumps(info))
    out = root.parent / "out"
    imported = None
    with pytest.MonkeyPatch.context() as mp:
        reads = _Reads(mp)
        for call in (lambda: read_lerobot_info(root), lambda: import_lerobot(root, out)):
            try:
                imported = call()
            except TapError:
                imported = None
    if json.dumps(changes) in ("{}", '{"codebase_version": "v3.0"}'):  # valid: it imports
        assert imported is not None
    if imported is not None:  # a valid info.json: the episodes are the dataset's own
        got = [read_episode(p) for p in imported]
        want = reference(dataset)
        assert [g.num_steps for g in got] == [w.num_steps for w in want]
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g.actions, w.actions)
    top = root.parent.resolve()
    assert [p for p in reads.paths if not p.is_relative_to(top)
            and "site-packages" not in p.parts and not str(p).startswith(("/proc", "/sys",
                                                                         "/usr", "/dev"))] == []


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    return checkpoint.save(TapPolicy(TapConfig()), tmp_path_factory.mktemp("ck") / "c")


@settings(max_examples=80, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(changes=st.dictionaries(st.sampled_from(["image_size", "encoder_channels", "d_model",
                                                "n_layers", "n_heads", "film", "dropout",
                                                "vocab_size", "token_grid", "extra"]),
                               _json, max_size=3),
       top=st.dictionaries(st.sampled_from(["config", "stage", "vocab", "version", "format"]),
                           _json, max_size=2))
@example(changes={}, top={})  # the sidecar as saved: it must load, with the saved weights
@example(changes={"dropout": 0.0}, top={})
def test_a_fuzzed_sidecar_loads_or_raises_tap_error(saved, tmp_path_factory, changes, top):
    folder = tmp_path_factory.mktemp("sc")
    path = folder / "c.safetensors"
    shutil.copy2(saved, path)
    meta = json.loads(saved.with_suffix(".json").read_text())
    meta["config"].update(changes)
    meta.update(top)
    path.with_suffix(".json").write_text(json.dumps(meta))
    try:
        loaded = checkpoint.load(path)
    except TapError:
        assert json.dumps([changes, top]) not in ('[{}, {}]', '[{"dropout": 0.0}, {}]'), (
            "a valid sidecar was refused")
        return
    # accepted: the config the sidecar says, and the saved weights unchanged
    for key, value in meta["config"].items():
        have = getattr(loaded.cfg, key)
        assert (tuple(have) if isinstance(have, (list, tuple)) else have) == (
            tuple(value) if isinstance(value, list) else value), key
    original = checkpoint.load(saved).state_dict()
    assert all(torch.equal(v, original[k]) for k, v in loaded.state_dict().items())


_column = st.one_of(
    st.lists(st.one_of(st.none(), st.integers(-5, 10**6), st.floats(), st.text(max_size=5)),
             min_size=1, max_size=6),
    st.lists(st.lists(st.floats(), max_size=8), min_size=1, max_size=6))


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.sampled_from(["data", "episodes"]), data=st.data())
def test_fuzzed_parquet_columns_import_or_raise_tap_error(dataset, tmp_path_factory, which,
                                                          data):
    """A column of the data file or of the episode index replaced by random values."""
    root = tmp_path_factory.mktemp("pq") / "ds"
    shutil.copytree(dataset, root)
    path = next((root / ("data" if which == "data" else "meta/episodes")).rglob("*.parquet"))
    table = pq.read_table(path)
    name = data.draw(st.sampled_from(table.column_names))
    values = data.draw(_column)
    values = (values * table.num_rows)[:table.num_rows]
    try:
        column = pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return
    pq.write_table(table.set_column(table.column_names.index(name), name, column), path)
    try:
        import_lerobot(root, root.parent / "out")
    except TapError:
        pass
