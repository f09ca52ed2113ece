"""A forged widget value sent over the app's own WebSocket (as any client can) is refused by
name, not raised inside Streamlit's parsing (workbench/widget_guard.py)."""

from __future__ import annotations

import asyncio
import math

import pytest
import websockets
from streamlit.proto.BackMsg_pb2 import BackMsg
from streamlit.proto.ForwardMsg_pb2 import ForwardMsg
from streamlit.proto.WidgetStates_pb2 import WidgetState

from tests.pages.test_browser import (
    free_port,
    seeded_workspace,
    start_app,
    stop_app,
    wait_healthy,
)
from workbench.widget_guard import widget_name


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = seeded_workspace(tmp_path_factory.mktemp("forged") / "ws")
    port = free_port()
    proc = start_app(root, port)
    try:
        wait_healthy(f"http://127.0.0.1:{port}", proc)
        yield f"ws://127.0.0.1:{port}/_stcore/stream"
    finally:
        stop_app(proc)


async def _rerun(ws, states: list[WidgetState] = ()) -> list:
    """Send one rerun of the Perturbation page with `states`; the elements it draws."""
    msg = BackMsg()
    msg.rerun_script.page_name = "perturbation"
    msg.rerun_script.widget_states.widgets.extend(states)
    await ws.send(msg.SerializeToString())
    drawn = []
    while True:
        fm = ForwardMsg()
        fm.ParseFromString(await asyncio.wait_for(ws.recv(), 180))
        if fm.WhichOneof("type") == "delta" and fm.delta.WhichOneof("type") == "new_element":
            drawn.append(fm.delta.new_element)
        if fm.WhichOneof("type") == "script_finished":
            return drawn


def _of(drawn: list, kind: str) -> list:
    return [getattr(e, kind) for e in drawn if e.WhichOneof("type") == kind]


FORGED = {"nan": {"double_value": math.nan}, "inf": {"double_value": math.inf},
          "text": {"string_value": "1; DROP TABLE labels"}}


async def _forge(url: str) -> tuple[list, dict[str, list], list]:
    """The page's elements before, with the Seed box's value forged as each of FORGED, and on
    an honest rerun after, in one session."""
    async with websockets.connect(url, subprotocols=["streamlit"], max_size=None) as ws:
        first = await _rerun(ws)
        seed = next(n for n in _of(first, "number_input") if n.label == "Seed")
        forged = {name: await _rerun(ws, [WidgetState(id=seed.id, **value)])
                  for name, value in FORGED.items()}
        return first, forged, await _rerun(ws)


def test_a_forged_value_for_an_integer_box_is_refused_by_name(server):
    first, forged, honest = asyncio.run(_forge(server))
    for name, after in forged.items():
        assert not _of(after, "exception"), name
        (refusal,) = [a.body for a in _of(after, "alert") if "was refused" in a.body]
        assert "pt_seed" in refusal, name
        # the page is drawn whole, with the box at its default
        assert [n.label for n in _of(after, "number_input")] == \
            [n.label for n in _of(first, "number_input")], name
    # and the session goes on, the refusal said once
    assert not _of(honest, "exception")
    assert not [a for a in _of(honest, "alert") if "was refused" in a.body]


def test_a_widget_is_named_by_its_key():
    assert widget_name("$$ID-c2aeb82cd2a4f86a3af1ccd67f95edb7-pt_seed") == "pt_seed"
    assert widget_name("$$ID-c2aeb82cd2a4f86a3af1ccd67f95edb7-None") == \
        "$$ID-c2aeb82cd2a4f86a3af1ccd67f95edb7-None"
