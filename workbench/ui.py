"""What every page shares: any failure shown as one named error, never a traceback, with paths
named relative to the workspace, and results kept for the inputs that made them."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import streamlit as st
from streamlit.errors import FragmentHandledException, StreamlitDuplicateElementKey

from tap_core import identity
from tap_core.errors import TapError
from tap_core.workspace import workspace_path

LOG = logging.getLogger("tap_workbench.pages")


class shows_errors:  # noqa: N801 (used as `with shows_errors():`, like contextlib's)
    """`with shows_errors() as shown:` an error raised inside is shown by `show` (st.error by
    default; a column's `col.error`, or `st.warning`) with `prefix`, and ends the block;
    afterwards `shown.failed` says whether it did. A TapError is shown as it is; any other
    exception (a library's, on input no check foresaw) by its type and message, its traceback
    going to the server's log only. Streamlit's st.stop / st.rerun pass (BaseException)."""

    def __init__(self, prefix: str = "", show: Callable[[str], Any] | None = None):
        self.prefix, self.show, self.failed = prefix, show, False

    def __enter__(self) -> shows_errors:
        return self

    def __exit__(self, kind, err, tb) -> bool:
        if kind is None or not issubclass(kind, Exception) or issubclass(
                kind, FragmentHandledException):  # a fragment's error, shown already
            return False
        self.failed = True
        if isinstance(err, TapError):
            text = str(err)
        else:
            LOG.error("a page failed", exc_info=(kind, err, tb))
            text = (f"{kind.__name__}: {str(err)[:300] or 'no message'} (an unexpected error; "
                    "the server's log holds its traceback)")
        (self.show or st.error)(self.prefix + workspace_relative(text))
        return True


def plural(n: int, noun: str) -> str:
    """'1 episode', '3 episodes'."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def workspace_relative(text: str) -> str:
    """`text` with the workspace's absolute path left out: what a page shows names files as
    the user sees them in the workspace."""
    root = str(workspace_path())
    return text.replace(root + "/", "").replace(root, ".")


def keep(key: str, signature: Any, value: Any) -> Any:
    """Store `value` in the session under `key`, with the inputs (`signature`) it came from."""
    st.session_state[key] = (signature, value)
    return value


def fresh(key: str, signature: Any) -> Any:
    """What `keep` stored under `key`, while it was computed from `signature`; else None."""
    stored = st.session_state.get(key)
    return stored[1] if stored and stored[0] == signature else None


def request_actor(typed: str | None = None) -> identity.Actor:
    """Who this request is (tap_core.identity): from the proxy's headers, the OIDC login or,
    locally, the typed name. Raises AuthError when the deployment does not vouch for it."""
    mode = identity.auth_mode()
    user = st.user.to_dict() if mode == "oidc" else None
    return identity.page_actor(st.context.headers, st.get_option("server.address") or "",
                               workspace_path(), typed=typed, oidc_user=user)


def gate() -> identity.Actor:
    """The request's actor; a refused request gets one named error and no page (st.stop): in
    OIDC mode with a "Log in" button, or "Log out" when the login itself was refused. A
    logged-in OIDC user gets a "Log out" in the sidebar."""
    try:
        actor = request_actor()
    except identity.AuthError as err:
        st.error(str(err), icon=":material/lock:")
        if identity.auth_mode() == "oidc" and "is_logged_in" in st.user:
            if st.user.is_logged_in:  # a login the workbench refused: let them change it
                st.button("Log out", on_click=st.logout)
            else:
                st.button("Log in", on_click=st.login, type="primary")
        st.stop()
    if actor.mode == "oidc":
        logout_button(actor)
    return actor


def logout_button(actor: identity.Actor) -> None:
    """The sidebar's "Log out" (st.logout), once a run however often the page gates."""
    try:
        st.sidebar.button("Log out", key="tap_logout", on_click=st.logout,
                          icon=":material/logout:", help=f"logged in as {actor.name}")
    except StreamlitDuplicateElementKey:  # drawn by an earlier gate() of this run
        pass
