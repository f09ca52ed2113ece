"""The checks that keep a file's `true` from passing for a count or a number."""

from __future__ import annotations

import json

import numpy as np

from tap_core.jsontypes import is_int, is_number


def test_booleans_are_neither_integers_nor_numbers():
    for value in json.loads('[true, false]'):
        assert not is_int(value) and not is_number(value)


def test_whole_numbers_and_reals_as_json_and_numpy_give_them():
    assert [is_int(v) for v in json.loads('[3, -1, 3.0, "3", null, [3]]')] == \
        [True, True, False, False, False, False]
    assert [is_number(v) for v in json.loads('[3, 2.5, "2.5", null, {}]')] == \
        [True, True, False, False, False]
    assert is_int(np.int64(4)) and is_number(np.float32(0.5)) and not is_int(np.float64(4))
    assert is_number(float("nan")) and is_number(float("inf"))  # finiteness is the caller's
