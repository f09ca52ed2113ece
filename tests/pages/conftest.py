"""Page tests run each page to the end in one AppTest run, so a replay's background render is
waited for (workbench.replay_panel.WAIT_S) unless a test asks for the pending view."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _replays_shown_in_one_run(monkeypatch):
    from workbench import replay_panel

    monkeypatch.setattr(replay_panel, "WAIT_S", 300.0)


def label_first_failure(page, key: str, reviewer: bool = False) -> dict:
    """On the Failure labelling page already open in `page`: what its identity area shows
    (annotator box, whether it is editable, the Adjudicate box, the role), then `key` and S
    pressed on the first failure; returns those and the saved episode's id."""
    import re

    from tests.pages.test_browser import wait_idle

    page.get_by_text("Role:").first.wait_for(timeout=120_000)
    if reviewer:  # a reviewer's queue opens on the disagreements: show them all
        wait_idle(page, timeout_s=120)
        page.locator("[data-testid=stSidebar] label").filter(has_text="all").first.click()
        page.wait_for_timeout(1000)
        wait_idle(page, timeout_s=120)
    page.get_by_role("button", name="Save and next").wait_for(timeout=300_000)
    wait_idle(page, timeout_s=120)
    box = page.get_by_role("textbox", name="Annotator")
    shown = {"name": box.input_value(), "editable": box.is_editable(),
             "adjudicate": page.get_by_text("Adjudicate (this is the final label)").count(),
             "role": page.get_by_text(re.compile(r"Role: \w+")).first.inner_text()}
    pick_with_key(page, key)
    page.keyboard.press("s")
    saved = page.get_by_text(re.compile(r"Saved .+ for episode \d+ \(")).first
    try:
        saved.wait_for(timeout=180_000)
    except Exception as err:  # noqa: BLE001 - say what the page showed instead
        raise AssertionError(f"{shown['name']}: no 'Saved' after {key} and S; the page showed: "
                             f"{page.locator('[data-testid=stMain]').inner_text()[:1500]}"
                             ) from err
    shown["episode"] = int(re.search(r"for episode (\d+) \(", saved.inner_text()).group(1))
    return shown


def pick_with_key(page, key: str, tries: int = 3) -> None:
    """Press `key` on the page until its choice's button shows as picked (primary): on a busy
    machine a key pressed while the page still mounts its shortcuts does nothing."""
    from tap_core.taxonomy import CHOICES

    name = CHOICES[[c.key for c in CHOICES].index(key)].name
    picked = page.locator("[data-testid=stMain] [data-testid=stBaseButton-primary]").filter(
        has_text=name)
    for _ in range(tries):
        page.locator("h1").first.click()  # focus on the page: keys go to its shortcuts
        page.keyboard.press(key)
        try:
            picked.first.wait_for(timeout=20_000)
            return
        except Exception:  # noqa: BLE001 - not picked yet: press it again
            continue
    raise AssertionError(f"the {key} key did not pick {name!r} in {tries} tries")
