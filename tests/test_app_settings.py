"""The app's own settings: `streamlit run workbench/app.py` (the design card's command, with no
flags) serves on loopback only and collects no usage statistics."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import tomllib

from tap_core import workspace
from tests.pages.test_browser import stop_app

REPO = Path(__file__).resolve().parents[1]


def test_config_toml_keeps_the_app_local_and_quiet():
    cfg = tomllib.loads((REPO / ".streamlit" / "config.toml").read_text())
    assert cfg["server"]["address"] == "localhost"
    assert cfg["browser"]["gatherUsageStats"] is False
    assert cfg["client"]["toolbarMode"] == "minimal"
    assert cfg["client"]["showErrorDetails"] == "none"


def test_an_uncaught_error_shows_no_traceback_or_path_in_the_browser(monkeypatch):
    """With the repository's config (AppTest reads it from the working directory), a page's
    uncaught error reaches the browser redacted: no traceback, no path."""
    from streamlit.testing.v1 import AppTest

    monkeypatch.chdir(REPO)
    at = AppTest.from_string('raise ValueError("/srv/secret/path")').run()
    (shown,) = at.exception
    assert shown.stack_trace == [] and "/srv/secret" not in shown.message


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(pid: int, port: int) -> list[str]:
    """The local addresses the process tree listens on at `port`."""
    procs = [psutil.Process(pid), *psutil.Process(pid).children(recursive=True)]
    return sorted({c.laddr.ip for p in procs for c in p.net_connections("inet")
                   if c.status == psutil.CONN_LISTEN and c.laddr.port == port})


def test_streamlit_run_listens_on_loopback_only(tmp_path):
    port = _free_port()
    env = {**os.environ, "TAP_WORKSPACE": str(tmp_path / "ws"), "MUJOCO_GL": "egl"}
    (tmp_path / "ws").mkdir()
    workspace.mark_seeded(tmp_path / "ws")
    # only the port is given: the address must come from .streamlit/config.toml
    proc = subprocess.Popen([sys.executable, "-m", "streamlit", "run", "workbench/app.py",
                             "--server.port", str(port)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        addresses: list[str] = []
        deadline = time.time() + 60
        while not addresses and time.time() < deadline and proc.poll() is None:
            time.sleep(0.5)
            addresses = _listening(proc.pid, port)
        assert addresses, "streamlit did not start listening within 60 s"
        assert all(a in ("127.0.0.1", "::1") for a in addresses), addresses
    finally:
        stop_app(proc, timeout=20)
