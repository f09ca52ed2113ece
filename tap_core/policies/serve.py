"""`tap serve`: any policy the workbench loads, served over the openpi websocket protocol.

The server sends its metadata on connecting (`metadata`), then answers each observation map with
`{"actions": (1, 7) float32, "server_timing": {...}}`, as openpi's `WebsocketPolicyServer` does,
so that `openpi_client.WebsocketClientPolicy` and `remote:` specs both talk to it. A request
that holds the key `tap/gradcam` (a map of `target`, and optionally `layer` and `action_space`,
as `tap_core.policies.attribution.gradcam` takes them) gets `{"cam": (H, W) float32}` instead:
Grad-CAM computed where the weights are. A request the server refuses gets one line of
text naming why (openpi's way of sending an error) and the connection stays open.

With TAP_SERVE_KEY set, a client must send `Authorization: Api-Key <key>` (openpi-client's
`api_key`; `remote:` sends TAP_REMOTE_KEY). `/healthz` answers OK.
"""

from __future__ import annotations

import contextlib
import hmac
import logging
import os
import threading
import time
from collections.abc import Iterator
from http import HTTPStatus
from typing import Any

import numpy as np
from PIL import Image
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import Server, ServerConnection, serve

from tap_core.errors import TapError
from tap_core.policies.attribution import gradcam
from tap_core.policies.base import AttributionUnavailable, Policy, PolicyInputError
from tap_core.policies.remote import DEFAULT_KEYS, GRADCAM_EXTENSION
from tap_core.policies.wire import MAX_MESSAGE, packb, unpackb

KEY_ENV = "TAP_SERVE_KEY"
MAX_PROMPT = 2000  # characters of an instruction
log = logging.getLogger(__name__)


class PolicyServer:
    """One policy behind the openpi protocol; `reply` is the whole request → reply rule."""

    def __init__(self, policy: Policy, api_key: str | None = None):
        self.policy = policy
        self.api_key = api_key if api_key is not None else os.environ.get(KEY_ENV) or None
        try:
            policy.attribution()
            extensions = [GRADCAM_EXTENSION]
        except AttributionUnavailable:
            extensions = []
        size = policy.input_size
        self.metadata = {
            "server": "tap-workbench", "policy": policy.name,
            "conditioning": sorted(policy.conditioning),
            "image_size": list(size) if size else None,
            "camera": DEFAULT_KEYS["camera"], "prompt": DEFAULT_KEYS["prompt"],
            "next": DEFAULT_KEYS["next"], "action_dim": 7, "action_horizon": 1,
            "extensions": extensions,
        }
        self.requests = 0

    # ------------------------------------------------------------------------- one request
    def _frame(self, message: dict, key: str) -> np.ndarray:
        frame = message.get(key)
        if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 \
                or frame.shape[-1] != 3:
            raise PolicyInputError(f"`{key}` must be a uint8 frame (H, W, 3)")
        size = self.policy.input_size
        if size and tuple(frame.shape[:2]) != tuple(size):
            frame = np.asarray(Image.fromarray(frame).resize(size[::-1], Image.BILINEAR))
        return frame[None]

    def _goal(self, message: dict) -> dict[str, Any]:
        prompt = message.get(DEFAULT_KEYS["prompt"])
        if DEFAULT_KEYS["next"] in message and "next_obs" in self.policy.conditioning:
            return {"next_obs": self._frame(message, DEFAULT_KEYS["next"])}
        if not isinstance(prompt, str) or not prompt.strip() or len(prompt) > MAX_PROMPT:
            raise PolicyInputError(f"`{DEFAULT_KEYS['prompt']}` must be an instruction of 1 to "
                                   f"{MAX_PROMPT} characters")
        return {"instruction": [prompt]}

    @staticmethod
    def _gradcam_options(message: dict) -> dict[str, str]:
        ask = message[GRADCAM_EXTENSION]
        if not isinstance(ask, dict) or not set(ask) <= {"target", "layer", "action_space"} \
                or not all(isinstance(v, str) and len(v) <= 200 for v in ask.values()):
            raise PolicyInputError(f"`{GRADCAM_EXTENSION}` must map target, layer and "
                                   "action_space to names")
        return {str(k): v for k, v in ask.items()}

    def reply(self, message: Any) -> dict[str, Any]:
        """The reply to one unpacked request (PolicyInputError / TapError when refused)."""
        if not isinstance(message, dict):
            raise PolicyInputError(f"a request must be a map, got {type(message).__name__}")
        frame, goal = self._frame(message, DEFAULT_KEYS["camera"]), self._goal(message)
        start = time.perf_counter()
        if GRADCAM_EXTENSION in message:
            out = {"cam": gradcam(self.policy, frame, **self._gradcam_options(message),
                                  **goal)[0]}
        else:
            out = {"actions": np.asarray(self.policy.predict(frame, **goal), dtype=np.float32)}
        out["server_timing"] = {"infer_ms": 1000 * (time.perf_counter() - start)}
        self.requests += 1
        return out

    # ------------------------------------------------------------------------- the socket
    def _check_key(self, connection: ServerConnection, request) -> Any:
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
        ws.send(packb(self.metadata))
        while True:
            try:
                message = ws.recv()
            except ConnectionClosed:
                return
            try:
                answer: bytes | str = packb(self.reply(unpackb(message)))
            except TapError as err:
                answer = f"{type(err).__name__}: {err}"
            except Exception as err:  # noqa: BLE001 - the client gets a line, the log the rest
                log.exception("request failed")
                answer = f"internal error: {type(err).__name__}: {str(err)[:200]}"
            try:
                ws.send(answer)
            except ConnectionClosed:
                return

    def server(self, host: str = "127.0.0.1", port: int = 8000) -> Server:
        """The listening websocket server (not yet serving: call `serve_forever`)."""
        return serve(self.handle, host, port, max_size=MAX_MESSAGE, compression=None,
                     process_request=self._check_key)


@contextlib.contextmanager
def serving(policy: Policy, host: str = "127.0.0.1", port: int = 0,
            api_key: str | None = None) -> Iterator[str]:
    """Serve `policy` on a thread for the block's duration; yields its ws:// URL (port 0: any
    free port)."""
    server = PolicyServer(policy, api_key=api_key).server(host, port)
    thread = threading.Thread(target=server.serve_forever, daemon=True, name="tap-serve")
    thread.start()
    try:
        yield f"ws://{host}:{server.socket.getsockname()[1]}"
    finally:
        server.shutdown()
        thread.join(timeout=5)
