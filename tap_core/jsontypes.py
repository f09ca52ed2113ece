"""Kinds of value read from untrusted JSON (sidecars, exports, datasets, label files).
Python's bool is an int, so a file's `true` would pass for a count or a number unless every
check refuses it: these two do."""

from __future__ import annotations

import numbers


def is_int(value) -> bool:
    """Whether a value is a whole number (a Python or NumPy integer, never a boolean)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_number(value) -> bool:
    """Whether a value is a real number (integer or float, NaN and infinity included; never a
    boolean)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)
