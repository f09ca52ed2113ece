"""Who is labelling, from the deployment, never from a text box; and what each role may do.

Set when the server starts (docs/security.md, "Serving to a team"):
- `TAP_AUTH=header`: a reverse proxy authenticates and names the user in a header
  (`TAP_AUTH_USER_HEADER`, default X-Forwarded-User; oauth2-proxy's --pass-user-headers, or
  X-Auth-Request-User in nginx auth_request mode) and proves it is the proxy with a shared secret
  in another (`TAP_AUTH_SECRET_HEADER`, default X-Tap-Proxy-Secret, value `TAP_AUTH_SECRET`). A
  request without the secret gets no page: a header that names a user is forged by anyone who
  reaches the app past the proxy.
- `TAP_AUTH=oidc`: Streamlit's own `st.login` / `st.user` (an [auth] section in secrets.toml).
  One claim of the provider's ID token names the person (`TAP_AUTH_NAME_CLAIM`, default
  `email`, refused while `email_verified` is false; `preferred_username` for Keycloak); a login
  without it gets no page. Groups come from the `groups` claim (`TAP_AUTH_GROUPS_CLAIM`).
- `TAP_AUTH=local` (the default): the typed name of today, allowed only while the server
  listens on loopback; the page says that names are not verified.

Roles (PERSON_ROLES): annotator (labels as themself), reviewer (also adjudicates and sees
everyone's quality), admin (also fixes gold labels, imports, merges and exports). From the
groups header (`tap-admin`, `tap-reviewer`), else from
`<workspace>/roles.json` ({"admin": [names], "reviewer": [names]}; anyone else is an
annotator). Without either, the one local user is an admin, and a proxied user an annotator.
The CLI is the starter's own hand: it acts as `TAP_USER` (default the login name), in the role
roles.json gives it (admin without one)."""

from __future__ import annotations

import getpass
import hmac
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from tap_core.errors import ConfigError, LabelStoreError, TapError
from tap_core.store import PERSON_ROLES, check_annotator

AUTH_VAR = "TAP_AUTH"
MODES = ("local", "header", "oidc")
USER_HEADER_VAR, DEFAULT_USER_HEADER = "TAP_AUTH_USER_HEADER", "X-Forwarded-User"
GROUPS_HEADER_VAR, DEFAULT_GROUPS_HEADER = "TAP_AUTH_GROUPS_HEADER", "X-Forwarded-Groups"
SECRET_HEADER_VAR, DEFAULT_SECRET_HEADER = "TAP_AUTH_SECRET_HEADER", "X-Tap-Proxy-Secret"
SECRET_VAR = "TAP_AUTH_SECRET"
NAME_CLAIM_VAR, DEFAULT_NAME_CLAIM = "TAP_AUTH_NAME_CLAIM", "email"
GROUPS_CLAIM_VAR, DEFAULT_GROUPS_CLAIM = "TAP_AUTH_GROUPS_CLAIM", "groups"
CLI_USER_VAR = "TAP_USER"
ROLES_FILE = "roles.json"
GROUP_ROLES = {"tap-admin": "admin", "tap-reviewer": "reviewer"}
LOOPBACK = ("localhost", "127.0.0.1", "::1")
# what each action needs, lowest role first
NEEDS = {"label": "annotator", "adjudicate": "reviewer", "review": "reviewer", "gold": "admin",
         "import": "admin", "merge": "admin", "export": "admin"}
RANK = {role: i for i, role in enumerate(PERSON_ROLES)}
LABEL_ACTIONS = {"annotator": "label", "adjudicator": "adjudicate", "gold": "gold"}  # by ROLES


class AuthError(TapError):
    """The request is not from the deployment's proxy or login: no page is served."""


class PermissionRefused(TapError):
    """The labeller's role does not allow the action."""


@dataclass(frozen=True)
class Actor:
    """Who acts: `name` (None while a local user has typed none), role, whether the deployment
    vouches for the name, and the mode it came from."""

    name: str | None
    role: str
    verified: bool
    mode: str


def auth_mode() -> str:
    mode = os.environ.get(AUTH_VAR, "local").strip() or "local"
    if mode not in MODES:
        raise ConfigError(f"{AUTH_VAR}={mode!r} must be one of {', '.join(MODES)}")
    return mode


def page_actor(headers: Mapping[str, str], server_address: str, root: Path,
               typed: str | None = None, oidc_user: Mapping[str, object] | None = None) -> Actor:
    """The actor of a page request: from the proxy's headers, the OIDC login, or (local mode,
    loopback only) the typed name. AuthError refuses the request."""
    mode = auth_mode()
    lower = {k.lower(): v for k, v in dict(headers or {}).items()}
    if mode == "header":
        secret = os.environ.get(SECRET_VAR, "")
        if not secret:
            raise AuthError(f"{AUTH_VAR}=header needs {SECRET_VAR}, the proxy's shared secret")
        given = lower.get(_header(SECRET_HEADER_VAR, DEFAULT_SECRET_HEADER), "")
        if not hmac.compare_digest(given.encode(), secret.encode()):
            raise AuthError("this workbench is served through its authenticating proxy only: "
                            "the request did not come through it")
        name = lower.get(_header(USER_HEADER_VAR, DEFAULT_USER_HEADER), "").strip()
        if not name:
            raise AuthError("the proxy named no user: sign in through it")
        name = vouched_name(name, "the proxy's user header")
        groups = [g.strip() for g in
                  lower.get(_header(GROUPS_HEADER_VAR, DEFAULT_GROUPS_HEADER), "").split(",")]
        return Actor(name, role_of(name, root, groups, default="annotator"), True, mode)
    if mode == "oidc":
        return oidc_actor(oidc_user or {}, root)
    if server_address not in LOOPBACK:
        raise AuthError(f"{AUTH_VAR}=local takes typed, unverified names, so it serves on "
                        f"loopback only, not on {server_address!r}: serve through a proxy with "
                        f"{AUTH_VAR}=header (docs/security.md)")
    name = check_annotator(typed) if typed and typed.strip() else None
    return Actor(name, role_of(name, root, [], default="admin"), False, mode)


def oidc_actor(user: Mapping[str, object], root: Path) -> Actor:
    """The actor of an OIDC login (`st.user`: the ID token's claims): named by the
    TAP_AUTH_NAME_CLAIM claim, in the role its groups claim or roles.json gives (an annotator
    without either). AuthError while nobody is logged in or the claim names nobody."""
    if "is_logged_in" not in user:  # what st.user holds without an [auth] section
        raise AuthError(f"{AUTH_VAR}=oidc needs an [auth] section in Streamlit's secrets.toml "
                        "(docs/security.md, \"Serving to a team\")")
    if user.get("is_logged_in") is not True:
        raise AuthError("log in to use this workbench: it takes who you are from its login")
    claim = os.environ.get(NAME_CLAIM_VAR, "").strip() or DEFAULT_NAME_CLAIM
    value = user.get(claim)
    if not isinstance(value, str) or not value.strip():
        raise AuthError(f"the login named no user: the provider's token has no {claim!r} claim, "
                        f"which names the annotator here ({NAME_CLAIM_VAR}); have the provider "
                        f"release it, or set {NAME_CLAIM_VAR} to a claim it does release")
    if claim == "email" and str(user.get("email_verified", "")).lower() == "false":
        raise AuthError(f"the provider has not verified the email {value!r} that would name you "
                        "here: verify it with the provider, then log in again")
    name = vouched_name(value, f"the login's {claim!r} claim")
    groups = user.get(os.environ.get(GROUPS_CLAIM_VAR, "").strip() or DEFAULT_GROUPS_CLAIM)
    if isinstance(groups, str):
        groups = groups.split(",")
    groups = [g.strip() for g in groups if isinstance(g, str)] if isinstance(groups, list) \
        else []
    return Actor(name, role_of(name, root, groups, default="annotator"), True, "oidc")


def vouched_name(name: str, source: str) -> str:
    """The deployment's name for the user, checked like a typed one (check_annotator: NFKC,
    no control, format or bidi character, one script); AuthError naming `source` if not."""
    try:
        return check_annotator(name)
    except LabelStoreError as err:
        raise AuthError(f"{source} names nobody this workbench can label as: {err}") from err


def cli_actor(root: Path) -> Actor:
    """The CLI's actor: `TAP_USER` or the login name, in its roles.json role (admin without
    one: whoever runs the CLI holds the store's files)."""
    name = check_annotator(os.environ.get(CLI_USER_VAR) or getpass.getuser())
    return Actor(name, role_of(name, root, [], default="admin"), False, "cli")


def role_of(name: str | None, root: Path, groups: list[str], default: str) -> str:
    """The highest role the groups give, else the one roles.json lists the name under, else
    `default` when there is no roles.json (an annotator when there is one)."""
    from_groups = [GROUP_ROLES[g] for g in groups if g in GROUP_ROLES]
    if from_groups:
        return max(from_groups, key=RANK.__getitem__)
    listed = read_roles(root)
    if listed is None:
        return default
    for role in ("admin", "reviewer"):
        if name and name in listed.get(role, []):
            return role
    return "annotator"


def read_roles(root: Path) -> dict[str, list[str]] | None:
    """`<root>/roles.json` checked ({"admin": [...], "reviewer": [...]}), or None without one."""
    path = Path(root) / ROLES_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text()) if path.stat().st_size < 2**20 else None
    except (OSError, ValueError, RecursionError) as err:
        raise ConfigError(f"{ROLES_FILE} is not readable JSON: {err}") from err
    if not isinstance(data, dict) or any(
            k not in ("admin", "reviewer") or not isinstance(v, list)
            or not all(isinstance(n, str) for n in v) for k, v in data.items()):
        raise ConfigError(f'{ROLES_FILE} must be {{"admin": [names], "reviewer": [names]}}')
    return {k: [check_annotator(n) for n in v] for k, v in data.items()}


def may(actor: Actor, action: str) -> bool:
    """Whether the actor's role allows `action` (no name check)."""
    return RANK[actor.role] >= RANK[NEEDS[action]]


def require(actor: Actor, action: str, annotator: str | None = None) -> None:
    """PermissionRefused unless the actor's role allows `action` (NEEDS), and, for a label,
    unless it is written under the actor's own name."""
    if not may(actor, action):
        raise PermissionRefused(f"{actor.name or 'you'} ({actor.role}) may not {action}: that "
                                f"takes the {NEEDS[action]} role (roles.json or the proxy's "
                                "groups)")
    if annotator is not None and actor.name is not None and check_annotator(annotator) \
            != actor.name:
        raise PermissionRefused(f"{actor.name} may not label as {annotator!r}: a label is "
                                "written under its labeller's own name")


def _header(var: str, default: str) -> str:
    return (os.environ.get(var) or default).strip().lower()

