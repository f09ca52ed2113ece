"""A policy in another process or on another machine, over the openpi websocket protocol
(spec kind `remote`).

    remote:ws://127.0.0.1:8000
    remote:ws://gpu-box:8000?camera=observation/image&state=observation/state&execute=4
    remote:ws://gpu-box:8000?ensemble=0.01&name=act_pumpkin

The protocol is openpi's (`openpi_client.websocket_client_policy`): on connecting, the server
sends one metadata map; then each request is one observation map and each reply a map whose
`actions` is a chunk (H, D) or one action (D,). Messages are msgpack with numpy arrays
(`tap_core.policies.wire`: no pickle). `tap serve` (tap_core.policies.serve) is such a server
for any policy the workbench loads; LeRobot checkpoints have one too (docs/bring-your-own.md).

Options (strings; each defaults to what the server's metadata names, then to openpi's LIBERO
names):
- `camera` (observation/image): the key of the frame, uint8 (H, W, 3);
- `size` (the metadata's `image_size`, else the frame as it is): HxW (or N) to resize it to;
- `prompt` (prompt): the key of the instruction; `next` (observation/next_image): of o_{t+1},
  for an inverse-dynamics server (metadata `conditioning` ["next_obs"]);
- `state` (none): the key of the robot state, our 13-D `Observation.state`, float32;
- `execute` (1): how many actions of each chunk run before the next query, or
  `ensemble` (off): temporal ensembling as ACT does it, a query every step and the chunks
  that cover the step averaged with weights exp(-ensemble * age), oldest first;
- `timeout` (30): seconds to wait for the connection and for each reply; `name`: the model name.

With TAP_REMOTE_KEY set, the client sends `Authorization: Api-Key <key>` (as openpi-client does).

The first 7 numbers of an action are ours (delta EE xyz, axis-angle, gripper 1 = open).

A reply may also carry `features`: one float vector (F,) (or (1, F)) per request, what the
server reads inside its policy for that step (`tap serve` of a native checkpoint sends f_theta's
readout; its metadata's `features` names the layer and width). `predict_features` returns the
actions with those vectors, and FeaturesUnavailable when a reply has none: that is how `tap
features train` learns a dictionary of a served policy (tap_core.features.readers).
A server that sends no reply in time, closes, reports an error (openpi sends it as text) or
sends anything but that is a RemoteError naming the server, never a stuck page.
"""

from __future__ import annotations

import os
import threading
import weakref
from collections import deque
from typing import Any

import numpy as np
from PIL import Image
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.sync.client import ClientConnection, connect

from tap_core.errors import ConfigError, TapError
from tap_core.policies.base import (
    GOALS,
    INSTRUCTION,
    AttributionUnavailable,
    PolicyInputError,
    as_instructions,
    as_uint8_frames,
    check_goal,
    parse_size,
    register_kind,
)
from tap_core.policies.spec import remote_address
from tap_core.policies.wire import MAX_MESSAGE, WireError, packb, unpackb

ACTION_DIM = 7
DEFAULT_KEYS = {"camera": "observation/image", "prompt": "prompt",
                "next": "observation/next_image"}
GRADCAM_EXTENSION = "tap/gradcam"  # a request holding this key asks for a Grad-CAM map
FEATURES_KEY = "features"  # a reply's optional per-step feature vector (F,)
MAX_FEATURES = 1 << 16  # numbers in one reply's feature vector
MAX_EXECUTE = 100
KEY_ENV = "TAP_REMOTE_KEY"  # sent as `Authorization: Api-Key <key>` (openpi-client's api_key)


class RemoteError(TapError, RuntimeError):
    """A policy server that cannot be reached, hangs, fails or answers out of protocol."""


class FeaturesUnavailable(RemoteError):
    """A policy server whose replies carry no `features` vector."""


def _number(name: str, text: str | None, default: float, low: float, high: float) -> float:
    if text is None:
        return default
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not low <= value <= high:
        raise ConfigError(f"{name}={text!r} must be a number between {low:g} and {high:g}")
    return value


class RemotePolicy:
    """A served policy as a `Policy`: `predict` queries the server once per frame and returns
    each chunk's first action; `episode(instruction)` acts through a rollout with the chunk
    rule (`execute` or `ensemble`) and the robot state."""

    def __init__(self, url: str, *, camera: str | None = None, size: str | None = None,
                 prompt: str | None = None, next: str | None = None, state: str | None = None,
                 execute: str | None = None, ensemble: str | None = None,
                 timeout: str | None = None, name: str | None = None):
        remote_address(url)  # a ws:// or wss:// URL, or ConfigError
        self.url = url
        self.timeout = _number("timeout", timeout, 30.0, 0.1, 3600.0)
        self.execute = int(_number("execute", execute, 1, 1, MAX_EXECUTE))
        if execute is not None and float(execute) != self.execute:
            raise ConfigError(f"execute={execute!r} must be a whole number of steps")
        self.ensemble = None if ensemble is None else _number("ensemble", ensemble, 0, 0, 100)
        if self.ensemble is not None and execute is not None:
            raise ConfigError("give execute= or ensemble=, not both")
        self._lock = threading.Lock()
        self._ws: ClientConnection | None = None
        self.metadata = self._connect()
        meta = self.metadata
        self.keys = {key: (given if given is not None else str(meta.get(key, default)))
                     for key, given, default in (
                         ("camera", camera, DEFAULT_KEYS["camera"]),
                         ("prompt", prompt, DEFAULT_KEYS["prompt"]),
                         ("next", next, DEFAULT_KEYS["next"]))}
        self.state_key = state if state is not None else meta.get("state")
        self.reads_state = bool(self.state_key)  # predict then takes state= (base.state_if_read)
        self.size = parse_size(size if size is not None else _size_text(meta.get("image_size")))
        self.name = name or str(meta.get("policy") or "remote")
        goals = meta.get("conditioning") or sorted(INSTRUCTION)
        if not isinstance(goals, list) or not goals or not set(goals) <= set(GOALS):
            raise RemoteError(f"{url} names conditioning {goals!r}; allowed: {', '.join(GOALS)}")
        self.conditioning = frozenset(goals)
        self.input_size = None  # frames of any size are resized to `size` before they travel
        self.extensions = frozenset(meta.get("extensions") or ())

    def __repr__(self) -> str:
        return f"RemotePolicy({self.url!r}, name={self.name!r})"

    # ------------------------------------------------------------------------- the wire
    def _connect(self) -> dict:
        key = os.environ.get(KEY_ENV)
        try:
            self._ws = connect(self.url, open_timeout=self.timeout, close_timeout=1,
                               max_size=MAX_MESSAGE, compression=None,
                               additional_headers={"Authorization": f"Api-Key {key}"}
                               if key else None).__enter__()  # held open; close() ends it
            # closed when the policy goes or at exit, while the connection's thread still runs
            # (a close during the interpreter's teardown would wait on a frozen thread)
            self._closer = weakref.finalize(self, self._ws.close)
            meta = unpackb(self._ws.recv(timeout=self.timeout))
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI, ConnectionClosed,
                WireError) as err:
            self.close()
            raise RemoteError(f"could not talk to a policy server at {self.url}: {type(err).__name__}: "
                              f"{str(err)[:160] or 'no message'}") from err
        if not isinstance(meta, dict):
            self.close()
            raise RemoteError(f"{self.url} sent {type(meta).__name__} as its metadata, not a map")
        return {str(k): v for k, v in meta.items()}

    def close(self) -> None:
        """Close the connection (a later query opens a new one)."""
        if self._ws is not None:
            self._closer.detach()
            self._ws.close()
            self._ws = None

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """One request and its reply, as openpi's `infer`; RemoteError on anything else."""
        with self._lock:
            if self._ws is None:
                self._connect()
            try:
                self._ws.send(packb(obs))
                reply = self._ws.recv(timeout=self.timeout)
            except TimeoutError as err:
                self.close()  # a late reply must not answer the next request
                raise RemoteError(f"the policy server at {self.url} sent no reply within "
                                  f"{self.timeout:g} s") from err
            except (ConnectionClosed, OSError) as err:
                self.close()
                raise RemoteError(f"the policy server at {self.url} closed the connection: "
                                  f"{str(err)[:160]}") from err
        if isinstance(reply, str):  # openpi sends a failure as text (its traceback)
            lines = [ln for ln in reply.strip().splitlines() if ln.strip()]
            raise RemoteError(f"the policy server at {self.url} failed: "
                              f"{(lines[-1] if lines else 'no message')[:300]}")
        try:
            out = unpackb(reply)
        except WireError as err:
            raise RemoteError(f"the policy server at {self.url} sent garbage: {err}") from err
        if not isinstance(out, dict):
            raise RemoteError(f"the policy server at {self.url} replied with a "
                              f"{type(out).__name__}, not a map")
        return out

    def chunk(self, obs: dict[str, Any]) -> np.ndarray:
        """The server's action chunk for one observation map: (H, 7) float32, finite."""
        return self._actions(self.infer(obs))

    def _actions(self, reply: dict[str, Any]) -> np.ndarray:
        actions = reply.get("actions")
        arr = actions if isinstance(actions, np.ndarray) else None
        if arr is None or arr.dtype.kind not in "iuf" or arr.ndim not in (1, 2) \
                or arr.shape[-1] < ACTION_DIM or arr.size == 0:
            shown = list(arr.shape) if arr is not None else type(actions).__name__
            raise RemoteError(f"the policy server at {self.url} sent `actions` {shown}; expected "
                              f"a chunk (H, D) or an action (D,) with D >= {ACTION_DIM}")
        arr = np.asarray(arr, dtype=np.float32).reshape(-1, arr.shape[-1])[:, :ACTION_DIM]
        if not np.isfinite(arr).all():
            raise RemoteError(f"the policy server at {self.url} sent actions that are not finite")
        return arr

    def _features(self, reply: dict[str, Any]) -> np.ndarray:
        feats = reply.get(FEATURES_KEY)
        if feats is None:
            raise FeaturesUnavailable(
                f"the policy server at {self.url} offers no features: its replies carry no "
                f"`{FEATURES_KEY}` vector (docs/bring-your-own.md; `tap serve` of a native "
                "checkpoint sends f_theta's readout)")
        if not isinstance(feats, np.ndarray) or feats.dtype.kind not in "iuf" \
                or feats.ndim not in (1, 2) or (feats.ndim == 2 and feats.shape[0] != 1) \
                or not 0 < feats.size <= MAX_FEATURES:
            shown = list(feats.shape) if isinstance(feats, np.ndarray) else type(feats).__name__
            raise RemoteError(f"the policy server at {self.url} sent `{FEATURES_KEY}` {shown}; "
                              f"expected one vector (F,) of 1 to {MAX_FEATURES} numbers")
        out = np.asarray(feats, dtype=np.float32).reshape(-1)
        if not np.isfinite(out).all():
            raise RemoteError(f"the policy server at {self.url} sent features that are not "
                              "finite")
        return out

    def predict_features(self, rgb, *, instruction=None, next_obs=None, state=None
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Each frame's first action (B, 7) and the feature vector its reply carries (B, F);
        FeaturesUnavailable when the server sends none."""
        actions, feats = [], []
        for obs in self.observations(rgb, instruction=instruction, next_obs=next_obs,
                                     state=state):
            reply = self.infer(obs)
            actions.append(self._actions(reply)[0])
            feats.append(self._features(reply))
        if len({len(f) for f in feats}) > 1:
            raise RemoteError(f"the policy server at {self.url} sent feature vectors of "
                              f"{sorted({len(f) for f in feats})} numbers: one width, please")
        return np.stack(actions), np.stack(feats)

    # ------------------------------------------------------------------------- observations
    def _frame(self, frame: np.ndarray) -> np.ndarray:
        if self.size is None or tuple(frame.shape[:2]) == self.size:
            return frame
        return np.asarray(Image.fromarray(frame).resize(self.size[::-1], Image.BILINEAR))

    def observation(self, frame: np.ndarray, *, instruction: str | None = None,
                    next_frame: np.ndarray | None = None, state=None) -> dict[str, Any]:
        """The server's observation map for one frame and its goal (and the robot state)."""
        obs: dict[str, Any] = {self.keys["camera"]: self._frame(frame)}
        if next_frame is not None:
            obs[self.keys["next"]] = self._frame(next_frame)
        else:
            obs[self.keys["prompt"]] = instruction
        if self.state_key:
            if state is None:
                raise PolicyInputError(f"{self.name!r} reads the robot state ({self.state_key}); "
                                       "give state=")
            obs[self.state_key] = np.asarray(state, dtype=np.float32)
        return obs

    def observations(self, rgb, *, instruction=None, next_obs=None, state=None) -> list[dict]:
        """The server's observation map of each frame (B, H, W, 3), with its goal and state."""
        frames = as_uint8_frames(rgb)
        b = frames.shape[0]
        goal = check_goal(self, b, instruction, next_obs)
        texts = as_instructions(instruction, b) if goal == "instruction" else [None] * b
        nexts = as_uint8_frames(next_obs, "next_obs") if goal == "next_obs" else [None] * b
        states = [None] * b if state is None else np.asarray(state, dtype=np.float32).reshape(b, -1)
        return [self.observation(frames[i], instruction=texts[i], next_frame=nexts[i],
                                 state=states[i]) for i in range(b)]

    def predict(self, rgb, *, instruction=None, next_obs=None, state=None) -> np.ndarray:
        """Each frame's first action (B, 7), one query per frame."""
        return np.stack([self.chunk(obs)[0] for obs in self.observations(
            rgb, instruction=instruction, next_obs=next_obs, state=state)])

    def episode(self, instruction: str) -> ChunkedActor:
        """An actor for one rollout: `act(obs)` follows the chunk rule."""
        if "instruction" not in self.conditioning:
            raise PolicyInputError(f"{self.name!r} reads {', '.join(sorted(self.conditioning))},"
                                   " not an instruction: it cannot act in a rollout")
        return ChunkedActor(self, instruction)

    # ------------------------------------------------------------------------- attribution
    def attribution(self, layer: str | None = None):
        raise AttributionUnavailable(
            f"{self.name!r} is served at {self.url}: its layers are on the server. Use the "
            "black-box occlusion maps, or Grad-CAM from the server when it offers "
            f"{GRADCAM_EXTENSION} (`tap serve` does)")

    def served_gradcam(self, rgb, *, instruction=None, next_obs=None, state=None,
                       target: str = "action_direction", layer: str | None = None,
                       action_space: str = "normalised", size=None) -> np.ndarray:
        """Grad-CAM maps (B, H, W) computed where the weights are (the server's
        `tap/gradcam` extension), at the frames' size or `size`; AttributionUnavailable when
        the server has none."""
        if GRADCAM_EXTENSION not in self.extensions:
            self.attribution()
        out_h, out_w = tuple(size) if size is not None else as_uint8_frames(rgb).shape[1:3]
        ask = {"target": target, "action_space": action_space,
               **({"layer": layer} if layer is not None else {})}
        maps = []
        for obs in self.observations(rgb, instruction=instruction, next_obs=next_obs,
                                     state=state):
            cam = self.infer({**obs, GRADCAM_EXTENSION: ask}).get("cam")
            if not isinstance(cam, np.ndarray) or cam.ndim != 2 or cam.dtype.kind != "f":
                raise RemoteError(f"the policy server at {self.url} sent no Grad-CAM map")
            maps.append(np.asarray(Image.fromarray(cam.astype(np.float32)).resize(
                (out_w, out_h), Image.BILINEAR)))
        return np.stack(maps).astype(np.float32)


class ChunkedActor:
    """One rollout of a served policy: a query, then the chunk's first `execute` actions; or,
    with `ensemble`, a query every step and the chunks covering it averaged (ACT's rule)."""

    def __init__(self, policy: RemotePolicy, instruction: str):
        self.policy, self.instruction = policy, instruction
        self.queue: deque[np.ndarray] = deque()
        self.chunks: list[tuple[int, np.ndarray]] = []  # (step queried, chunk), oldest first
        self.t = 0
        self.queries = 0

    def _query(self, obs) -> np.ndarray:
        self.queries += 1
        return self.policy.chunk(self.policy.observation(
            obs.rgb, instruction=self.instruction, state=obs.state))

    def act(self, obs) -> np.ndarray:
        m = self.policy.ensemble
        if m is None:
            if not self.queue:
                self.queue.extend(self._query(obs)[: self.policy.execute])
            action = self.queue.popleft()
        else:
            self.chunks.append((self.t, self._query(obs)))
            self.chunks = [(t0, c) for t0, c in self.chunks if self.t - t0 < len(c)]
            rows = np.stack([c[self.t - t0] for t0, c in self.chunks])  # oldest first
            w = np.exp(-m * np.arange(len(rows)))
            action = (w[:, None] * rows).sum(0) / w.sum()
        self.t += 1
        return np.asarray(action, dtype=np.float64)


def _size_text(value: Any) -> str | None:
    if isinstance(value, (list, tuple)) and len(value) == 2:
        return f"{value[0]}x{value[1]}"
    return None if value is None else str(value)


@register_kind("remote")
def load(path: str, **options: str) -> RemotePolicy:
    """`remote:ws://HOST:PORT[?options]`: see the module docstring."""
    return RemotePolicy(path, **options)
