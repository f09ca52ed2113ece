"""A widget value from the browser that Streamlit's own parsing cannot read is refused, not
raised. Streamlit deserializes the browser's widget states before any page code runs (so no
`shows_errors` can catch what fails there), and it hands a deserializer whatever value field a
message carries: a forged NaN for an integer box makes `int(nan)` raise on every rerun of that
session. Guarded, the value is dropped, the widget shows its default, and the page names the
refusal (`show_refusals`)."""

from __future__ import annotations

import logging
import threading

import streamlit as st
from streamlit.proto.WidgetStates_pb2 import WidgetState
from streamlit.runtime.scriptrunner import get_script_run_ctx
from streamlit.runtime.state import session_state as streamlit_state

LOG = logging.getLogger("tap_workbench.pages")
_LOCK = threading.Lock()
_REFUSED: dict[str, set[str]] = {}  # session id -> the widgets whose value was refused


def widget_name(widget_id: str) -> str:
    """The user's key inside a Streamlit widget id (`$$ID-<hash>-<key>`), else the id."""
    key = widget_id.rsplit("-", 1)[-1] if widget_id.startswith("$$ID-") else widget_id
    return key if key and key != "None" else widget_id


def _guarded(read):
    def read_or_refuse(states, widget_id: str):
        try:
            return read(states, widget_id)
        except KeyError:
            raise
        except Exception as err:  # what the browser sent is not a value of this widget
            ctx = get_script_run_ctx(suppress_warning=True)
            with _LOCK:
                refused = _REFUSED.setdefault(ctx.session_id if ctx else "", set())
                if widget_name(widget_id) not in refused:
                    refused.add(widget_name(widget_id))
                    LOG.warning("refused a widget value from the browser for %s: %s: %s",
                                widget_name(widget_id), type(err).__name__, err)
            # an empty state in its place (not a deletion: Streamlit may be iterating)
            states.states[widget_id] = streamlit_state.Serialized(WidgetState(id=widget_id))
            raise KeyError(widget_id) from err  # read as absent: the widget's default
    read_or_refuse.tap_guarded = True
    return read_or_refuse


def install() -> None:
    """Guard every session's widget reads in this server process (idempotent)."""
    with _LOCK:
        if not getattr(streamlit_state.WStates.__getitem__, "tap_guarded", False):
            streamlit_state.WStates.__getitem__ = _guarded(streamlit_state.WStates.__getitem__)


def refusals() -> set[str]:
    """The widgets whose browser value this session had refused since last asked."""
    ctx = get_script_run_ctx(suppress_warning=True)
    with _LOCK:
        return _REFUSED.pop(ctx.session_id if ctx else "", set())


def show_refusals() -> None:
    """One named warning for the values the guard refused in this session's rerun."""
    names = refusals()
    if names:
        st.warning(f"The browser sent a value that is not one of its widget's for "
                   f"{', '.join(sorted(names))}: it was refused, and the widget shows its default.",
                   icon=":material/block:")
