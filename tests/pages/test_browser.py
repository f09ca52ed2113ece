"""The real-browser test: the app started on a free port, headless Chromium (Debian package
`chromium`) driven by Playwright, every page of workbench/app.py opened through the sidebar,
no exception box on any, one screenshot per page. Screenshots go to a temporary folder, or to
docs/screenshots/ (the README's) with TAP_SCREENSHOTS=1, so a test run leaves the tree clean."""

from __future__ import annotations

import ast
import importlib.util
import os
import re
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from tests.conftest import require_or_skip
from tests.pages.conftest import label_first_failure

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = Path("/usr/bin/chromium")
README_SHOTS = REPO / "docs" / "screenshots"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-quic",
                 "--no-first-run"]

pytestmark = pytest.mark.browser


def app_pages() -> list[tuple[str, str, str]]:
    """PAGES of workbench/app.py, read without running the script."""
    tree = ast.parse((REPO / "workbench" / "app.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "PAGES"
                                                for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError("workbench/app.py has no PAGES list")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_healthy(url: str, proc: subprocess.Popen, timeout: float = 45.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"streamlit exited with {proc.returncode}")
        try:
            with urllib.request.urlopen(f"{url}/_stcore/health", timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.3)
    raise AssertionError(f"streamlit did not answer at {url} within {timeout} s")


def seeded_workspace(root: Path) -> Path:
    """A temporary workspace seeded from fixtures/; small checkpoints and episodes are added
    when the fixtures have none, so the attention page has something to show."""
    os.environ["TAP_WORKSPACE"] = str(root)
    try:
        from tap_core.workspace import workspace_dir

        workspace_dir()
        if not list((root / "checkpoints").glob("*stage1*.safetensors")):
            from tests.pages.test_attention_page import seed_workspace

            seed_workspace(root)
    finally:
        del os.environ["TAP_WORKSPACE"]
    return root


def start_app(root: Path, port: int, **env: str) -> subprocess.Popen:
    """`streamlit run workbench/app.py` on loopback `port` over the workspace `root`."""
    cmd = [sys.executable, "-m", "streamlit", "run", str(REPO / "workbench" / "app.py"),
           "--server.port", str(port), "--server.address", "127.0.0.1",
           "--server.headless", "true", "--browser.gatherUsageStats", "false",
           "--server.fileWatcherType", "none"]
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "TAP_WORKSPACE": str(root),
                                            "MUJOCO_GL": "egl", **env})


def stop_app(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """Stop a server `start_app` (or any test) started: terminate, then kill if it lingers."""
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    """The app on a free port over a seeded workspace: (url, workspace root)."""
    if not CHROMIUM.exists():
        require_or_skip("browser", "headless Chromium missing: apt-get install chromium "
                                   "(Debian package)")
    if importlib.util.find_spec("playwright") is None:
        require_or_skip("browser", "pip install playwright (no browser download needed: the "
                                   "test uses /usr/bin/chromium)")
    root = seeded_workspace(tmp_path_factory.mktemp("browser") / "ws")
    port = free_port()
    proc = start_app(root, port)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, proc)
        yield url, root
    finally:
        stop_app(proc)


@pytest.fixture(scope="module")
def app_url(app):
    return app[0]


# per page, an element that appears once its slowest part is drawn
READY = {
    "home": "[data-testid=stMain] [data-testid=stDataFrame] >> nth=2",  # the three tables
    "attention": "[data-testid=stMain] [data-testid=stImage] >> nth=4",  # masses, frame, 3 maps
    "failures": "[data-testid=stMain] video",  # the replay (or the stored video)
    "scaling": "[data-testid=stMain] [data-testid=stImage] >> nth=5",  # 2 sweeps x 2 + 2 comparisons
}


def running(page) -> bool:
    """True while a script run is visibly in progress: an element is still marked stale from
    the previous run (Streamlit sets data-stale="true" until the rerun redraws it), a spinner
    or skeleton shows, or the status widget says it is running."""
    return bool(page.evaluate(
        "() => !!document.querySelector('[data-stale=\"true\"]')"
        " || !!document.querySelector('[data-testid=stSpinner], [data-testid=stSkeleton]')"
        " || (() => { const w = document.querySelector('[data-testid=stStatusWidget]');"
        " return !!w && /stop|running/i.test(w.innerText); })()"))


def wait_idle(page, timeout_s: float = 45.0) -> None:
    """Until the script run has finished: nothing stale, no spinner, for about a second."""
    deadline, quiet = time.monotonic() + timeout_s, 0
    while quiet < 4:
        if time.monotonic() > deadline:
            raise AssertionError(f"the page was still running after {timeout_s} s")
        quiet = 0 if running(page) else quiet + 1
        page.wait_for_timeout(250)


def screenshot(page, path: Path) -> None:
    """The whole page: Streamlit scrolls inside stMain, so grow the viewport to its height."""
    height = page.evaluate(
        "() => { const m = document.querySelector('[data-testid=stMain]');"
        " return m ? m.scrollHeight : document.body.scrollHeight; }")
    page.set_viewport_size({"width": 1400, "height": int(min(max(height, 1000), 8000))})
    page.wait_for_timeout(300)
    page.screenshot(path=str(path), full_page=True)
    page.set_viewport_size({"width": 1400, "height": 1000})


def test_every_page_opens_without_an_exception(app_url, tmp_path) -> None:
    from playwright.sync_api import sync_playwright

    pages = app_pages()
    shots = README_SHOTS if os.environ.get("TAP_SCREENSHOTS") == "1" else tmp_path
    shots.mkdir(parents=True, exist_ok=True)
    failures = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(app_url)
            page.wait_for_selector("[data-testid=stApp]", timeout=30_000)
            page.wait_for_selector("[data-testid=stSidebarNavLink]", timeout=30_000)
            wait_idle(page)
            links = page.locator("[data-testid=stSidebarNavLink]")
            assert links.count() == len(pages), f"{links.count()} sidebar links for {len(pages)}"
            for script, title, _icon in pages:
                links.filter(has_text=title).first.click()
                page.wait_for_timeout(1000)  # the run starts after the click is sent
                wait_idle(page, timeout_s=90)
                page.wait_for_selector("[data-testid=stMain]", timeout=30_000)
                ready = READY.get(Path(script).stem)
                if ready:  # what the page draws last: wait for it, then for the run to end
                    page.locator(ready).first.wait_for(timeout=90_000)
                    wait_idle(page, timeout_s=90)
                if Path(script).stem == "attention":  # the first view: the region masses
                    assert page.get_by_text("Where each model looks").count()
                shot = shots / f"{Path(script).stem}.png"
                screenshot(page, shot)
                boxes = page.locator("[data-testid=stException]")
                if boxes.count():
                    failures.append(f"{script}: {boxes.first.inner_text()[:400]}")
                assert shot.stat().st_size > 1000
                if Path(script).stem == "attention":
                    export_what_is_on_screen(page)
            run_two_policies(page, shots / "perturbation_run.png")
        finally:
            browser.close()
    assert not failures, "\n".join(failures)


def export_what_is_on_screen(page) -> None:
    """The Attention page's export takes the frame on screen as its one row, and its figure
    (the frame and the instruction in it: tests/pages/test_attention_page.py) is drawn.

    The button is pressed once the page is idle. A press that starts no run at all (the page
    never turns stale; Streamlit drops a press now and then, streamlit/streamlit#156) is
    pressed once more, as a person would; a run that ends without the figure, or an error
    box, fails with what the Export section shows."""
    page.get_by_text("Export", exact=True).click()
    rows = page.locator("[data-testid=stMultiSelect]").filter(has_text="Rows: frames")
    rows.wait_for(timeout=60_000)
    frame = page.locator("[data-testid=stSlider]").filter(has_text="Frame").first
    frame.locator("input").first.focus()  # the Frame slider: moved with the arrow keys
    for _ in range(3):
        page.keyboard.press("ArrowRight")
        page.wait_for_timeout(150)  # faster than a run: the runs in between are cut short
    wait_idle(page, timeout_s=90)
    on_screen = int(frame.locator("[data-testid=stSliderThumbValue]").inner_text())
    assert re.findall(r"\b\d+\b", rows.inner_text()) == [str(on_screen)], rows.inner_text()
    done = page.get_by_text("attention grid (PNG, 300 dpi)")
    errors = page.locator("[data-testid=stException], [data-testid=stAlertContentError]")
    for _press in range(2):
        wait_idle(page, timeout_s=90)
        page.get_by_role("button", name="Export figure").click()
        started = False
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not (done.count() or errors.count()):
            started = started or running(page)
            page.wait_for_timeout(250)
        if done.count() or errors.count() or started:
            break
    section = page.locator("[data-testid=stExpander]").filter(has_text="Export figure")
    assert not errors.count(), errors.first.inner_text()[:400]
    assert done.count(), f"no figure after Export figure: {section.first.inner_text()[:400]}"
    import io

    from PIL import Image

    with page.expect_download() as got:
        page.get_by_role("button", name="PNG", exact=True).click()
    said = Image.open(io.BytesIO(Path(got.value.path()).read_bytes())).text["Description"]
    assert f"frames {on_screen}," in said, (on_screen, said)  # the frame on screen, exported


def run_two_policies(page, shot: Path) -> None:
    """On the perturbation page, run the two default policies: both replays, from both cameras,
    must show."""
    page.locator("[data-testid=stSidebarNavLink]").filter(has_text="Perturbation").first.click()
    page.wait_for_timeout(1000)
    wait_idle(page, timeout_s=90)
    page.get_by_role("button", name="Run", exact=True).click()
    # two rollouts and their replays from both cameras: about 15 s here, several times that
    # with Mesa's softpipe (CI's other-machine pass)
    page.locator("[data-testid=stMain] video >> nth=3").wait_for(timeout=300_000)
    wait_idle(page, timeout_s=120)
    assert not page.locator("[data-testid=stException]").count()
    screenshot(page, shot)


def press_7_then_s(page) -> tuple[int, str]:
    """Press the 7 key's choice and S; (episode id, the "Saved ..." message) once it shows."""
    page.keyboard.press("7")
    page.wait_for_timeout(500)
    page.keyboard.press("s")
    saved = page.get_by_text(re.compile(r"Saved .+ for episode \d+ \(")).first
    saved.wait_for(timeout=60_000)
    said = saved.inner_text()
    return int(re.search(r"for episode (\d+) \(", said).group(1)), said


def stored_labels(root, episode: int, annotator: str) -> list[tuple]:
    """(category, subtype, onset) of each label `annotator` stored for `episode`."""
    from tap_core.store import LabelStore

    store = LabelStore(f"sqlite:///{root / 'results.db'}")
    try:
        return [(lab.category, lab.subtype, lab.onset_frame) for lab in store.labels(episode)
                if lab.annotator == annotator]
    finally:
        store.close()


def test_a_key_pressed_while_the_replay_renders_is_the_stored_label(app) -> None:
    """Labelling in the browser: open an episode whose replay is not rendered yet, press 7 and
    S while it renders; the store then holds exactly the 7 key's label from this annotator,
    with no onset (none was set)."""
    from playwright.sync_api import sync_playwright

    from tap_core.taxonomy import CHOICES

    url, root = app
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(f"{url}/failures?annotator=keys")
            # the first episode's replay (rendered by the test above, or now: minutes under
            # softpipe on a busy machine)
            page.locator("[data-testid=stMain] video").first.wait_for(timeout=300_000)
            wait_idle(page, timeout_s=120)
            page.get_by_label("Episode", exact=True).click()  # the next episode: not rendered
            page.locator("[role=option]").nth(1).click()
            page.get_by_text("Replaying step").first.wait_for(timeout=60_000)
            page.locator("h1").first.click()  # focus off the selectbox: keys go to the page
            episode, _ = press_7_then_s(page)
        finally:
            browser.close()
    choice = CHOICES[[c.key for c in CHOICES].index("7")]
    assert stored_labels(root, episode, "keys") == [(choice.category, choice.subtype, None)]


def test_keys_work_right_after_typing_a_name_and_pressing_enter(app) -> None:
    """A focus trap (issue 40, item 3): type the annotator's name and press Enter, then 7 and
    S: the name stays as typed, and the 7 key's label is stored under it."""
    from playwright.sync_api import sync_playwright

    from tap_core.taxonomy import CHOICES

    url, root = app
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(f"{url}/failures")
            page.locator("[data-testid=stMain] video").first.wait_for(timeout=300_000)
            wait_idle(page, timeout_s=120)
            name = page.locator("[data-testid=stSidebar] input[type=text]").first
            name.click()
            name.fill("focus")
            name.press("Enter")
            wait_idle(page, timeout_s=60)
            episode, said = press_7_then_s(page)
            assert name.input_value() == "focus"  # the 7 went to the page, not the box
        finally:
            browser.close()
    choice = CHOICES[[c.key for c in CHOICES].index("7")]
    assert said == f"Saved {choice.title[2:]} for episode {episode} (no onset)."
    assert stored_labels(root, episode, "focus") == [(choice.category, choice.subtype, None)]


# ----------------------------------------------------------------------------- a team's proxy
NGINX = Path("/usr/sbin/nginx")
PROXY_SECRET = "proxy-secret-for-the-test"
USERS = {"alice": "alice-pw", "bob": "bob-pw", "rita": "rita-pw"}
REVIEWERS = ("rita",)  # by the proxy's groups map below
NGINX_CONF = """
user root;
worker_processes 1;
daemon off;
pid {tmp}/nginx.pid;
error_log {tmp}/error.log;
events {{ worker_connections 64; }}
http {{
  access_log off;
  client_body_temp_path {tmp}/body;
  proxy_temp_path {tmp}/proxy;
  fastcgi_temp_path {tmp}/fastcgi;
  uwsgi_temp_path {tmp}/uwsgi;
  scgi_temp_path {tmp}/scgi;
  map $http_upgrade $connection_upgrade {{ default upgrade; '' close; }}
  map $remote_user $tap_groups {{ rita "tap-reviewer"; default ""; }}
  server {{
    listen 127.0.0.1:{port};
    auth_basic "TAP Workbench";
    auth_basic_user_file {tmp}/htpasswd;
    location / {{
      proxy_pass http://127.0.0.1:{app_port};
      proxy_http_version 1.1;
      proxy_set_header Upgrade $http_upgrade;
      proxy_set_header Connection $connection_upgrade;
      proxy_set_header Host $host;
      proxy_set_header X-Forwarded-User $remote_user;
      proxy_set_header X-Forwarded-Groups $tap_groups;
      proxy_set_header X-Tap-Proxy-Secret "{secret}";
      proxy_read_timeout 86400;
    }}
  }}
}}
"""


@pytest.fixture(scope="module")
def team(tmp_path_factory):
    """The app in header mode behind nginx with basic auth (docs/security.md's configuration):
    (proxy url, direct url, workspace root)."""
    if not NGINX.exists():
        require_or_skip("proxy", "nginx missing: apt-get install nginx-light (Debian package)")
    if not CHROMIUM.exists() or importlib.util.find_spec("playwright") is None:
        require_or_skip("browser", "headless Chromium or playwright missing")
    tmp = tmp_path_factory.mktemp("team")
    root = seeded_workspace(tmp / "ws")
    app_port, port = free_port(), free_port()
    (tmp / "htpasswd").write_text("".join(f"{u}:{{PLAIN}}{p}\n" for u, p in USERS.items()))
    (tmp / "nginx.conf").write_text(NGINX_CONF.format(tmp=tmp, port=port, app_port=app_port,
                                                      secret=PROXY_SECRET))
    app = start_app(root, app_port, TAP_AUTH="header", TAP_AUTH_SECRET=PROXY_SECRET)
    proxy = subprocess.Popen([str(NGINX), "-p", str(tmp), "-c", str(tmp / "nginx.conf"),
                              "-e", str(tmp / "error.log")], stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    try:
        wait_healthy(f"http://127.0.0.1:{app_port}", app)
        yield f"http://127.0.0.1:{port}", f"http://127.0.0.1:{app_port}", root
    finally:
        for proc in (proxy, app):
            stop_app(proc)


def _label_as(browser, url: str, user: str, key: str) -> dict:
    """Sign in through the proxy as `user`, press `key` and S on the first failure; what the
    page showed."""
    context = browser.new_context(viewport={"width": 1400, "height": 1000},
                                  http_credentials={"username": user, "password": USERS[user]})
    try:
        page = context.new_page()
        page.goto(f"{url}/failures")
        return label_first_failure(page, key, reviewer=user in REVIEWERS)
    finally:
        context.close()


def test_a_team_labels_through_the_proxy_under_the_names_it_vouches_for(team, capsys) -> None:
    """Two annotators and a reviewer sign in through nginx: each label is stored under the
    proxy's name and role, nobody can type another name, only the reviewer may adjudicate, a
    forged header straight to Streamlit gets no page, and a tampered log is caught."""
    import sqlite3

    from playwright.sync_api import sync_playwright

    from tap_core.cli import main
    from tap_core.store import LabelStore
    from tap_core.taxonomy import CHOICES

    proxy_url, direct_url, root = team
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            seen = {user: _label_as(browser, proxy_url, user, key)
                    for user, key in (("alice", "1"), ("bob", "7"), ("rita", "1"))}
            forged = browser.new_context(extra_http_headers={"X-Forwarded-User": "alice",
                                                             "X-Tap-Proxy-Secret": "a guess"})
            page = forged.new_page()
            page.goto(f"{direct_url}/failures")
            page.get_by_text("through its authenticating proxy only").wait_for(timeout=60_000)
            refused = {"nav": page.locator("[data-testid=stSidebarNavLink]").count(),
                       "label": page.get_by_text("Save and next").count()}
            forged.close()
        finally:
            browser.close()
    for user in ("alice", "bob", "rita"):
        assert seen[user]["name"] == user and not seen[user]["editable"], seen[user]
    assert "annotator" in seen["alice"]["role"] and "reviewer" in seen["rita"]["role"]
    assert (seen["alice"]["adjudicate"], seen["bob"]["adjudicate"], seen["rita"]["adjudicate"]) \
        == (0, 0, 1)
    assert refused == {"nav": 0, "label": 0}
    url = f"sqlite:///{root / 'results.db'}"
    store = LabelStore(url)
    try:
        for user, key in (("alice", "1"), ("bob", "7"), ("rita", "1")):
            choice = CHOICES[[c.key for c in CHOICES].index(key)]
            mine = [lab for lab in store.labels(seen[user]["episode"]) if lab.annotator == user]
            assert [(lab.category, lab.subtype, lab.person_role) for lab in mine] == [
                (choice.category, choice.subtype, "reviewer" if user == "rita" else "annotator")]
        assert store.verify().holds
    finally:
        store.close()
    assert main(["labels", "verify", "--store", url]) == 0
    with sqlite3.connect(root / "results.db") as conn:
        conn.execute("UPDATE labels SET annotator = 'bob' WHERE annotator = 'alice'")
    assert main(["labels", "verify", "--store", url]) == 1
    assert "edited" in capsys.readouterr().out


# ------------------------------------------------- keys right after a drag (issue 40, item 3)
def drag_slider(page, label: str, fraction: float) -> int:
    """Drag the slider `label` with the mouse from its thumb to `fraction` of its track and
    let go; the frame its thumb then shows."""
    slider = page.locator("[data-testid=stSlider]").filter(has_text=label).first
    thumb = slider.locator("input[type=range]").first.locator("xpath=../..")  # react-aria's
    thumb.scroll_into_view_if_needed()
    t, box = thumb.bounding_box(), slider.locator("[role=group] > div").first.bounding_box()
    page.mouse.move(t["x"] + t["width"] / 2, t["y"] + t["height"] / 2)
    page.mouse.down()
    x = box["x"] + box["width"] * fraction
    for step in range(1, 6):  # a drag, not a click: the thumb follows the pointer
        page.mouse.move(t["x"] + (x - t["x"]) * step / 5, t["y"] + t["height"] / 2)
    page.mouse.up()
    return int(slider.locator("[data-testid=stSliderThumbValue]").inner_text())


def open_labelling(page, url: str, query: str) -> None:
    """The Failure labelling page with `query`, its first episode's replay drawn and idle."""
    page.goto(f"{url}/failures?{query}")
    page.locator("[data-testid=stMain] video").first.wait_for(timeout=300_000)
    wait_idle(page, timeout_s=120)


def saved_episode(page) -> int:
    """The episode id of the "Saved ..." message, once it shows."""
    saved = page.get_by_text(re.compile(r"Saved .+ for episode \d+ \(")).first
    try:
        saved.wait_for(timeout=60_000)
    except Exception as err:  # noqa: BLE001 - say what the page showed instead
        shown = page.locator("[data-testid=stAlert], [data-testid=stSidebar] input").all()
        raise AssertionError("no 'Saved': " + " | ".join(
            e.input_value() if e.evaluate("e => e.tagName") == "INPUT" else e.inner_text()
            for e in shown)) from err
    return int(re.search(r"for episode (\d+) \(", saved.inner_text()).group(1))


def test_s_pressed_right_after_dragging_the_slider_saves_its_onset(app) -> None:
    """A focus trap (issue 40, item 3): after a mouse drag the slider's own input holds the
    focus, where Streamlit's shortcuts ignore every key. Pick 7, drag the frame slider and
    press S at once: the 7 key's label is stored with the dragged frame as its onset."""
    from playwright.sync_api import sync_playwright

    from tap_core.taxonomy import CHOICES

    url, root = app
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            open_labelling(page, url, "annotator=drag")
            forecast = page.get_by_text("Forecast of the mlp detector").first  # issue 43
            forecast.wait_for(timeout=60_000)
            chart = forecast.locator("xpath=ancestor::div[@data-testid='stElementContainer'][1]"
                                     "/preceding-sibling::div[1]//img").evaluate(
                "(img) => [img.naturalWidth, img.naturalHeight]")
            page.locator("h1").first.click()
            page.keyboard.press("7")
            wait_idle(page, timeout_s=60)
            frame = drag_slider(page, "Frame (marks the failure onset)", 0.4)
            page.keyboard.press("s")
            episode = saved_episode(page)
        finally:
            browser.close()
    choice = CHOICES[[c.key for c in CHOICES].index("7")]
    assert frame > 0 and chart[0] > 2 * chart[1] > 300  # the forecast chart, wide, above it
    assert stored_labels(root, episode, "drag") == [(choice.category, choice.subtype, frame)]


def episode_uid(root, episode: int) -> str:
    """The stored episode's uid (its replay files are named by it)."""
    from tap_core.store import LabelStore

    store = LabelStore(f"sqlite:///{root / 'results.db'}")
    try:
        return store.episode(episode)["uid"]
    finally:
        store.close()


def what_the_page_shows(page) -> str:
    """The text of the Label tab's visible labels table, suggestion and message lines."""
    tables = page.locator("[data-testid=stMain] [data-testid=stDataFrame]:visible table")
    notes = page.locator("[data-testid=stMain] [data-testid=stAlert]:visible")
    return " | ".join([*tables.all_inner_texts(), *notes.all_inner_texts()])


def name_then_keys(page, name: str, key: str, fraction: float) -> tuple[int, int]:
    """Type the annotator's name and Enter, press `key` at once, drag the frame slider to
    `fraction` and press S at once: (episode saved, the frame dragged to)."""
    box = page.locator("[data-testid=stSidebar] input[type=text]").first
    box.click()
    box.fill(name)
    box.press("Enter")
    page.keyboard.press(key)
    wait_idle(page, timeout_s=60)
    frame = drag_slider(page, "Frame (marks the failure onset)", fraction)
    page.keyboard.press("s")
    return saved_episode(page), frame


def test_two_blind_annotators_in_two_tabs_never_see_each_other(app) -> None:
    """Blind labelling (issue 40, item 1), in two browsers with Blind on: neither page shows
    the other's label, onset (the replay's overlay) or the suggestion, before and after a
    reload; the keys pressed right after typing the name and right after dragging the slider
    store exactly the label and onset each annotator gave."""
    from playwright.sync_api import sync_playwright

    from tap_core.taxonomy import CHOICES

    url, root = app
    people = {"blind_a": ("1", 0.3), "blind_b": ("7", 0.6)}
    saved, shown, pages = {}, {}, {}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            for name, (key, fraction) in people.items():  # a, then b on the episode a did
                context = browser.new_context(viewport={"width": 1400, "height": 1000})
                pages[name] = page = context.new_page()
                open_labelling(page, url, "blind=1")
                shown[name, "before"] = what_the_page_shows(page)
                saved[name] = name_then_keys(page, name, key, fraction)
            uid = episode_uid(root, saved["blind_a"][0])
            for name in ("blind_b", "blind_a"):  # b first: a's own view then draws a's onset
                page = pages[name]
                page.reload()  # keeps ?annotator= and ?blind=1: opens the first episode again
                page.locator("[data-testid=stMain] video").first.wait_for(timeout=300_000)
                wait_idle(page, timeout_s=120)
                shown[name, "after"] = what_the_page_shows(page)
                blind = page.locator("[data-testid=stSidebar] [data-testid=stCheckbox]").filter(
                    has_text="Blind").first
                assert blind.get_attribute("data-selected") == "true", page.url
                if name == "blind_b":  # b's replays of the episode never drew a's onset
                    drawn = sorted((root / "replays").glob(f"{uid}-*-onset*.mp4"))
        finally:
            browser.close()
    (ep_a, frame_a), (ep_b, frame_b) = saved["blind_a"], saved["blind_b"]
    assert ep_a == ep_b and frame_a != frame_b  # both labelled the same failure
    for (name, when), text in shown.items():
        other = "blind_b" if name == "blind_a" else "blind_a"
        assert other not in text and "Suggestion:" not in text, (name, when, text)
    assert "blind_a" in shown["blind_a", "after"] and "blind_b" in shown["blind_b", "after"]
    assert [p.name for p in drawn if p.name.endswith(f"-onset{frame_a}.mp4")] == []
    assert any(p.name.endswith(f"-onset{frame_b}.mp4") for p in drawn)  # b's own: drawn
    for name, (key, _) in people.items():
        choice = CHOICES[[c.key for c in CHOICES].index(key)]
        assert stored_labels(root, saved[name][0], name) == [
            (choice.category, choice.subtype, saved[name][1])]
