"""`tap serve`: any policy the workbench loads, served over the openpi websocket protocol.

The server sends its metadata on connecting (`metadata`), then answers each observation map with
`{"actions": (1, 7) float32, "server_timing": {...}}`, as openpi's `WebsocketPolicyServer` does,
so that `openpi_client.WebsocketClientPolicy` and `remote:` specs both talk to it. A request
that holds the key `tap/gradcam` (a map of `target`, and optionally `layer` and `action_space`,
as `tap_core.policies.attribution.gradcam` takes them) gets `{"cam": (H, W) float32}` instead:
Grad-CAM computed where the weights are. A native checkpoint's replies also carry
`features`: f_theta's readout for that step (d_model float32), and its metadata names it
(`features`: {"layer": "f_theta.readout", "width": d_model}), so a dictionary of a served
policy can be learned from the client's side (`tap features train`, layer `served`). Other
policies send no features. A request the server refuses gets one line of
text naming why (openpi's way of sending an error) and the connection stays open.

With TAP_SERVE_KEY set, a client must send `Authorization: Api-Key <key>` (openpi-client's
`api_key`; `remote:` sends TAP_REMOTE_KEY). `/healthz` answers OK.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
from PIL import Image

from tap_core.policies.attribution import gradcam
from tap_core.policies.base import AttributionUnavailable, Policy, PolicyInputError, exclusive
from tap_core.policies.native import NativePolicy
from tap_core.policies.remote import DEFAULT_KEYS, FEATURES_KEY, GRADCAM_EXTENSION
from tap_core.policies.wire_server import WireServer

MAX_PROMPT = 2000  # characters of an instruction
READOUT = "f_theta.readout"  # what a native checkpoint's replies carry as `features`


class PolicyServer(WireServer):
    """One policy behind the openpi protocol; `reply` is the whole request → reply rule."""

    def __init__(self, policy: Policy, api_key: str | None = None):
        super().__init__(api_key)
        self.policy = policy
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
        if isinstance(policy, NativePolicy):
            self.metadata[FEATURES_KEY] = {"layer": READOUT,
                                           "width": int(policy.model.cfg.d_model)}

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
        elif isinstance(self.policy, NativePolicy):
            out = self._with_readout(frame, goal)
        else:
            out = {"actions": np.asarray(self.policy.predict(frame, **goal), dtype=np.float32)}
        out["server_timing"] = {"infer_ms": 1000 * (time.perf_counter() - start)}
        return out


    def _with_readout(self, frame: np.ndarray, goal: dict[str, Any]) -> dict[str, Any]:
        """A native policy's actions and f_theta's readout on the frame (FEATURES_KEY)."""
        seen: list = []
        with exclusive(self.policy):  # one request's hook at a time
            handle = self.policy.model.f_theta.register_forward_hook(
                lambda _m, _i, out: seen.append(out.detach()))
            try:
                actions = self.policy.predict(frame, **goal)
            finally:
                handle.remove()
        return {"actions": np.asarray(actions, dtype=np.float32),
                FEATURES_KEY: seen[0][0].float().cpu().numpy().astype(np.float32)}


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
