"""TAP_AUTH=oidc through a real OpenID Connect login: the app started with an [auth] section in
a temporary secrets.toml (docs/security.md's configuration) against oidc-provider-mock on a
loopback port; Chromium logs two people in through the provider's authorize form, each labels
under the name its ID token gives and in the role its groups give, a token without the naming
claim gets no page, and logging out returns to the gate."""

from __future__ import annotations

import importlib.util
import re
import secrets

import pytest

from tests.conftest import require_or_skip
from tests.pages.conftest import label_first_failure
from tests.pages.test_browser import (
    CHROMIUM,
    CHROMIUM_ARGS,
    free_port,
    seeded_workspace,
    start_app,
    stop_app,
    wait_healthy,
)

pytestmark = pytest.mark.browser

# the provider's users: subject -> ID token claims (beyond `sub`)
CLAIMS = {
    "a11ce": {"email": "alice@lab.example", "email_verified": True, "name": "Alice"},
    "b0b": {"email": "bob@lab.example", "email_verified": True,
            "groups": ["staff", "tap-admin"]},
    "carol": {"name": "Carol"},  # no email: the claim that names an annotator is missing
}
SECRETS_TOML = """[auth]
redirect_uri = "http://localhost:{port}/oauth2callback"
cookie_secret = "{cookie_secret}"
client_id = "tap-workbench"
client_secret = "{client_secret}"
server_metadata_url = "http://localhost:{idp_port}/.well-known/openid-configuration"
"""


@pytest.fixture(scope="module")
def oidc_app(tmp_path_factory):
    """The app in oidc mode, logging in through oidc-provider-mock: (url, workspace root)."""
    if not CHROMIUM.exists() or importlib.util.find_spec("playwright") is None:
        require_or_skip("browser", "headless Chromium or playwright missing")
    if importlib.util.find_spec("oidc_provider_mock") is None or \
            importlib.util.find_spec("authlib") is None:
        require_or_skip("oidc", "pip install oidc-provider-mock 'streamlit[auth]' (the [dev] "
                                "extra)")
    from oidc_provider_mock import User, run_server_in_thread

    tmp = tmp_path_factory.mktemp("oidc")
    root = seeded_workspace(tmp / "ws")
    users = [User(sub=sub, claims=claims) for sub, claims in CLAIMS.items()]
    with run_server_in_thread(port=0, user_claims=users) as idp:
        port = free_port()
        toml = tmp / "secrets.toml"
        toml.write_text(SECRETS_TOML.format(port=port, idp_port=idp.server_port,
                                            cookie_secret=secrets.token_hex(16),
                                            client_secret=secrets.token_hex(16)))
        app = start_app(root, port, TAP_AUTH="oidc", STREAMLIT_SECRETS_FILES=str(toml))
        try:
            wait_healthy(f"http://127.0.0.1:{port}", app)
            # the redirect_uri's host: the login's cookies are set for it
            yield f"http://localhost:{port}", root
        finally:
            stop_app(app)


def log_in(page, url: str, sub: str) -> dict:
    """At the gate (the page open in `page`): what it shows, then "Log in" and `sub`'s button
    on the provider's authorize form, back to the app's root."""
    page.get_by_role("button", name="Log in").wait_for(timeout=60_000)
    gate = {"said": page.locator("[data-testid=stAlert]").inner_text(),
            "nav": page.locator("[data-testid=stSidebarNavLink]").count(),
            "label": page.get_by_text("Save and next").count()}
    page.get_by_role("button", name="Log in").click()
    page.get_by_role("button", name=sub, exact=True).click()  # the provider's form
    # the callback sets the login's cookie and redirects to the app's root
    page.wait_for_url(re.compile(re.escape(url) + r"/?(\?.*)?$"), timeout=60_000)
    return gate


def label_as(browser, url: str, sub: str, key: str, then=None) -> tuple[dict, dict]:
    """In a browser context of its own, log in as `sub` from the gate of /failures, open the
    Failure labelling page from the sidebar and label its first failure with `key` and S; then
    `then(page)`. (What the gate showed, what the page showed.)"""
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    try:
        page = context.new_page()
        page.goto(f"{url}/failures")
        gate = log_in(page, url, sub)
        page.locator("[data-testid=stSidebarNavLink]").filter(
            has_text="Failure labelling").first.click()
        shown = label_first_failure(page, key)
        if then is not None:
            then(page)
        return gate, shown
    finally:
        context.close()


def test_two_people_log_in_through_oidc_and_label_under_their_tokens_names(oidc_app) -> None:
    """alice (no group: an annotator) and bob (tap-admin) log in through the provider in
    two browser contexts: each sees their email in the disabled annotator box and their label
    is stored under it, in their role; bob logs out, back to the gate, and in again as carol,
    whose token has no email: she gets no page but a named refusal."""
    from playwright.sync_api import sync_playwright

    from tap_core.store import LabelStore
    from tap_core.taxonomy import CHOICES

    url, root = oidc_app
    after: dict = {}

    def log_out_and_in_as_carol(page) -> None:
        page.get_by_role("button", name="Log out").click()
        page.get_by_role("button", name="End session").click()  # the provider's form
        after["gate"] = log_in(page, url, "carol")
        page.get_by_text("has no 'email' claim").wait_for(timeout=60_000)
        page.get_by_role("button", name="Log out").wait_for(timeout=60_000)  # drawn last
        after["refused"] = {"nav": page.locator("[data-testid=stSidebarNavLink]").count(),
                            "label": page.get_by_text("Save and next").count(),
                            "said": page.locator("[data-testid=stAlert]").inner_text()}

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            gates, seen = {}, {}
            gates["a11ce"], seen["a11ce"] = label_as(browser, url, "a11ce", "1")
            gates["b0b"], seen["b0b"] = label_as(browser, url, "b0b", "7",
                                                 then=log_out_and_in_as_carol)
        finally:
            browser.close()
    for gate in (*gates.values(), after["gate"]):
        assert "log in to use this workbench" in gate["said"]
        assert (gate["nav"], gate["label"]) == (0, 0), gate
    assert (after["refused"]["nav"], after["refused"]["label"]) == (0, 0)
    assert "the provider's token has no 'email' claim" in after["refused"]["said"]
    assert (seen["a11ce"]["adjudicate"], seen["b0b"]["adjudicate"]) == (0, 1)
    store = LabelStore(f"sqlite:///{root / 'results.db'}")
    try:
        for sub, key, role in (("a11ce", "1", "annotator"), ("b0b", "7", "admin")):
            name = CLAIMS[sub]["email"]
            assert seen[sub]["name"] == name and not seen[sub]["editable"], seen[sub]
            assert role in seen[sub]["role"]
            choice = CHOICES[[c.key for c in CHOICES].index(key)]
            mine = [lab for lab in store.labels(seen[sub]["episode"]) if lab.annotator == name]
            assert [(lab.category, lab.subtype, lab.person_role) for lab in mine] == [
                (choice.category, choice.subtype, role)]
        assert store.verify().holds
    finally:
        store.close()
