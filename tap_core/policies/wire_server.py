"""The server side of the openpi websocket protocol, for any policy behind it: `/healthz`, the
`Api-Key` check (TAP_SERVE_KEY), the metadata on connecting, then one reply per request. A
request refused by name (a TapError) or failing gets one line of text, as openpi sends an
error, and the connection stays open. Light (websockets and the wire format only), so that a
server in another venv (scripts/serve_lerobot.py) runs the same loop as `tap serve`."""

from __future__ import annotations

import hmac
import logging
import os
from http import HTTPStatus
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.server import Server, ServerConnection, serve

from tap_core.errors import TapError
from tap_core.policies.wire import MAX_MESSAGE, packb, unpackb

KEY_ENV = "TAP_SERVE_KEY"
log = logging.getLogger(__name__)


class WireServer:
    """Subclasses set `metadata` and write `reply(message) -> dict`; `on_connect()` runs as a
    client connects (a new episode)."""

    metadata: dict[str, Any]

    def __init__(self, api_key: str | None = None):
        self.api_key = api_key if api_key is not None else os.environ.get(KEY_ENV) or None
        self.requests = 0

    def reply(self, message: Any) -> dict[str, Any]:
        raise NotImplementedError

    def on_connect(self) -> None:
        """Called as a client connects; nothing by default."""

    def check_key(self, connection: ServerConnection, request) -> Any:
        """`/healthz`, and a 401 without the API key when the server has one."""
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if self.api_key is None:
            return None
        given = request.headers.get("Authorization", "")
        if not hmac.compare_digest(given.encode(), f"Api-Key {self.api_key}".encode()):
            return connection.respond(HTTPStatus.UNAUTHORIZED, "an API key is needed\n")
        return None

    def handle(self, ws: ServerConnection) -> None:
        """One client: the metadata, then a reply to each request until it closes."""
        self.on_connect()
        ws.send(packb(self.metadata))
        while True:
            try:
                message = ws.recv()
            except ConnectionClosed:
                return
            try:
                answer: bytes | str = packb(self.reply(unpackb(message)))
                self.requests += 1
            except TapError as err:
                answer = f"{type(err).__name__}: {err}"
            except Exception as err:  # noqa: BLE001 - the client gets a line, the log the rest
                log.exception("request failed")
                answer = f"internal error: {type(err).__name__}: {str(err)[:200]}"
            try:
                ws.send(" ".join(answer.split()) if isinstance(answer, str) else answer)
            except ConnectionClosed:
                return

    def server(self, host: str = "127.0.0.1", port: int = 8000) -> Server:
        """The listening websocket server (not yet serving: call `serve_forever`)."""
        return serve(self.handle, host, port, max_size=MAX_MESSAGE, compression=None,
                     process_request=self.check_key)
