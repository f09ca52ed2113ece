"""Property tests of the perturbation spec parser and the sweep CSV reader: random input either
parses or raises the project's own TapError, never anything else, and never writes a file."""

from __future__ import annotations

import contextlib
import os
import tempfile

from hypothesis import given, settings
from hypothesis import strategies as st

from tap_core.errors import TapError
from tap_core.evaluation.grids import parse_sweep, sweep_dimensions
from tap_core.scaling.table import read_sweep

_number = st.one_of(st.integers(-100, 100).map(str), st.floats(allow_nan=True).map(repr),
                    st.sampled_from(["", "-", "1e400", "nan", "inf", "0x10", " 3 "]))
_range = st.builds(lambda parts, sep: sep.join(parts), st.lists(_number, max_size=4),
                   st.sampled_from([":", ",", ";", ""]))
_spec = st.one_of(
    st.builds(lambda d, r: f"{d}={r}", st.sampled_from([*sweep_dimensions(), "camera", ""]),
              _range),
    st.text(max_size=30),
)


@contextlib.contextmanager
def in_empty_folder():
    """Run in a fresh empty working folder, then check that nothing was written into it."""
    old = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)
        try:
            yield
            assert os.listdir(tmp) == []
        finally:
            os.chdir(old)


@settings(max_examples=150, deadline=None)
@given(spec=_spec)
def test_random_sweep_specs_parse_or_raise_tap_error(spec):
    with in_empty_folder():
        try:
            points = parse_sweep(spec)
        except TapError:
            points = None
    if points is not None:
        assert points and all("=" in name for name in points)


_header = st.lists(st.sampled_from(["stage1_steps", "stage2_steps", "avg_partial", "avg_entire",
                                    "avg_all", "carrot_partial", "carrot_entire", "x", ""]),
                   max_size=8)
_cell = st.one_of(_number, st.text(max_size=6))
_csv = st.builds(lambda head, rows: "\n".join([",".join(head), *(",".join(r) for r in rows)]),
                 _header, st.lists(st.lists(_cell, max_size=8), max_size=4))


@settings(max_examples=150, deadline=None)
@given(data=st.one_of(_csv.map(str.encode), st.binary(max_size=60)))
def test_random_sweep_csvs_read_or_raise_tap_error(data):
    with in_empty_folder():
        try:
            df = read_sweep(data, name="random.csv")
        except TapError as err:
            assert "random.csv" in str(err)
        else:
            assert len(df.columns) >= 5
