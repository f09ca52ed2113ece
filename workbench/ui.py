"""What every page shares: a TapError shown as one named error, never a traceback, and results
kept for the inputs that made them."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import streamlit as st

from tap_core.errors import TapError


class shows_errors:  # noqa: N801 (used as `with shows_errors():`, like contextlib's)
    """`with shows_errors() as shown:` a TapError raised inside is shown by `show` (st.error by
    default; a column's `col.error`, or `st.warning`) with `prefix`, and ends the block;
    afterwards `shown.failed` says whether it did. Any other exception propagates."""

    def __init__(self, prefix: str = "", show: Callable[[str], Any] | None = None):
        self.prefix, self.show, self.failed = prefix, show, False

    def __enter__(self) -> shows_errors:
        return self

    def __exit__(self, kind, err, _tb) -> bool:
        if kind is None or not issubclass(kind, TapError):
            return False
        self.failed = True
        (self.show or st.error)(f"{self.prefix}{err}")
        return True


def keep(key: str, signature: Any, value: Any) -> Any:
    """Store `value` in the session under `key`, with the inputs (`signature`) it came from."""
    st.session_state[key] = (signature, value)
    return value


def fresh(key: str, signature: Any) -> Any:
    """What `keep` stored under `key`, while it was computed from `signature`; else None."""
    stored = st.session_state.get(key)
    return stored[1] if stored and stored[0] == signature else None
