"""Serve a LeRobot checkpoint (ACT, Diffusion, SmolVLA, ...) over the openpi websocket protocol,
so that the workbench uses it as a `remote:ws://HOST:PORT` policy.

It runs INSIDE the LeRobot venv (LeRobot cannot share the project's venv), built by
`bash scripts/lerobot_compat.sh --build-only`:

    $HOME/.cache/tap-workbench/lerobot-venv/bin/python scripts/serve_lerobot.py CHECKPOINT \
        [--host 127.0.0.1] [--port 8000] [--device cpu] [--name act_carrot]

CHECKPOINT is a `pretrained_model` folder (config.json, model.safetensors and the
policy_pre/postprocessor files `lerobot-train` writes), or a training run's output folder (its
checkpoints/last/pretrained_model is served).

The protocol is `tap serve`'s (tap_core.policies.serve) and openpi's: on connecting, the client
gets one metadata map naming the keys this policy reads (`camera`: its image feature, `state`:
its state feature, `prompt`: "task", `image_size`, `conditioning`, `action_horizon`, `policy`,
and every input / output feature with its type and shape). Each request is an observation map
(frames uint8 (H, W, 3), state float (D,), `task` a string); the reply is
`{"actions": (H, D) float32, "server_timing": {"infer_ms": ...}}`, every action of the chunk
unnormalised by the checkpoint's own postprocessor. A request out of format gets one line of
text naming what is wrong, and the connection stays open.

At start it refuses, by name, a checkpoint whose normalisation does not cover its features:
LeRobot skips normalising a feature silently when the stats hold no entry under its name.
With TAP_SERVE_KEY set, a client must send `Authorization: Api-Key <key>` (as `tap serve`).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.processor import NormalizerProcessorStep, UnnormalizerProcessorStep
from lerobot.utils.constants import OBS_STATE

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the protocol: light modules
from tap_core.errors import TapError  # noqa: E402
from tap_core.policies.wire_server import WireServer  # noqa: E402

PROMPT = "task"  # LeRobot's key of the instruction
MAX_PROMPT = 2000  # characters of an instruction
STATS_NEEDED = {
    NormalizationMode.MEAN_STD: ("mean", "std"),
    NormalizationMode.MIN_MAX: ("min", "max"),
    NormalizationMode.QUANTILES: ("q01", "q99"),
    NormalizationMode.QUANTILE10: ("q10", "q90"),
}
log = logging.getLogger("serve_lerobot")


class Refused(Exception):
    """A checkpoint this server will not serve; the message names why."""


class BadRequest(TapError, ValueError):
    """A request out of the observation format the metadata announces."""


# ----------------------------------------------------------------------------- the checkpoint
def pretrained_folder(path: str) -> str:
    """The folder holding config.json: `path` itself, or a training run's last checkpoint."""
    root = Path(path)
    if not root.exists():
        return path  # a Hub repo id: from_pretrained fetches it
    for cand in (root, root / "pretrained_model", root / "checkpoints" / "last" / "pretrained_model"):
        if (cand / "config.json").is_file():
            return str(cand)
    raise Refused(f"{path}: no config.json here, nor under pretrained_model/ or "
                  "checkpoints/last/pretrained_model/ (a LeRobot checkpoint folder)")


def _step(pipeline, kind: type):
    steps = [s for s in pipeline.steps if isinstance(s, kind)]
    return steps[0] if steps else None


def normalization_gaps(cfg: PreTrainedConfig, preprocessor, postprocessor) -> list[str]:
    """Each feature the config asks to normalise that its processors would pass through
    untouched: no (un)normalizer step, the feature not among the step's, another mode, or no
    stats under the feature's name (LeRobot then skips it without a word)."""
    gaps = []
    for file, pipeline, kind, features in (
            ("policy_preprocessor", preprocessor, NormalizerProcessorStep, cfg.input_features),
            ("policy_postprocessor", postprocessor, UnnormalizerProcessorStep,
             cfg.output_features)):
        step = _step(pipeline, kind)
        for key, feature in features.items():
            mode = NormalizationMode(cfg.normalization_mapping.get(
                feature.type.value, NormalizationMode.IDENTITY))
            if mode == NormalizationMode.IDENTITY:
                continue
            if step is None:
                gaps.append(f"{key} ({mode.value}): {file} has no {kind.__name__}")
                continue
            stats = (step.stats or {}).get(key, {})
            missing = [name for name in STATS_NEEDED.get(mode, ()) if name not in stats]
            keys = step.normalize_observation_keys
            if key not in step.features:
                gaps.append(f"{key} ({mode.value}): not among {file}'s features")
            elif step.norm_map.get(feature.type, NormalizationMode.IDENTITY) != mode:
                gaps.append(f"{key}: the config says {mode.value}, {file} says "
                            f"{step.norm_map.get(feature.type, NormalizationMode.IDENTITY).value}")
            elif keys is not None and feature.type != FeatureType.ACTION and key not in keys:
                gaps.append(f"{key} ({mode.value}): left out of {file}'s normalize_observation_keys")
            elif missing:
                gaps.append(f"{key} ({mode.value}): {file}'s stats hold no {', '.join(missing)} "
                            f"for it (stats are for: {', '.join(sorted(step.stats or {})) or 'none'})")
    return gaps


def _features(features: dict[str, PolicyFeature]) -> dict[str, dict[str, Any]]:
    return {key: {"type": f.type.value, "shape": list(f.shape)} for key, f in features.items()}


# ----------------------------------------------------------------------------- the server
class LeRobotServer(WireServer):
    """One LeRobot policy behind the openpi protocol; `reply` is the whole request rule."""

    def __init__(self, checkpoint: str, device: str | None = None, name: str | None = None,
                 api_key: str | None = None):
        path = pretrained_folder(checkpoint)
        try:
            cfg = PreTrainedConfig.from_pretrained(path)
        except Exception as err:  # noqa: BLE001 - any failure to read it is a refusal
            raise Refused(f"{checkpoint}: not a LeRobot policy config: {err}") from err
        if device is None:
            device = cfg.device if cfg.device and (cfg.device == "cpu"
                                                  or torch.cuda.is_available()) else "cpu"
        cfg.device = device
        self.cfg = cfg
        self.policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
        self.policy.to(device)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            cfg, pretrained_path=path,
            preprocessor_overrides={"device_processor": {"device": device}})
        gaps = normalization_gaps(cfg, self.preprocessor, self.postprocessor)
        if gaps:
            raise Refused(f"{checkpoint}: its normalisation does not cover its features, so "
                          "LeRobot would skip it silently: " + "; ".join(gaps))
        if not cfg.image_features:
            raise Refused(f"{checkpoint}: a {cfg.type} policy without an image feature; the "
                          "workbench sends frames")
        self.device = torch.device(device)
        super().__init__(api_key)
        self.lock = threading.Lock()
        camera = next(iter(cfg.image_features))
        state = cfg.robot_state_feature
        self.metadata = {
            "server": "lerobot", "policy": name or f"lerobot_{cfg.type}", "type": cfg.type,
            "camera": camera, "state": OBS_STATE if state else None,
            "prompt": PROMPT, "image_size": list(cfg.image_features[camera].shape[1:]),
            "conditioning": ["instruction"],
            "action_dim": int(cfg.action_feature.shape[0]) if cfg.action_feature else None,
            "input_features": _features(cfg.input_features),
            "output_features": _features(cfg.output_features),
            "extensions": [],
        }
        warm = self.reply(self.blank_request())  # runs the whole path once before serving
        self.metadata["action_horizon"] = int(warm["actions"].shape[0])

    def blank_request(self) -> dict[str, Any]:
        """A request of the right keys and shapes (black frames, zero state)."""
        request: dict[str, Any] = {PROMPT: "warm up"}
        for key, f in self.cfg.input_features.items():
            if f.type == FeatureType.VISUAL:
                request[key] = np.zeros((*f.shape[1:], f.shape[0]), np.uint8)
            else:
                request[key] = np.zeros(f.shape, np.float32)
        return request

    # ------------------------------------------------------------------------- one request
    def _tensor(self, key: str, feature: PolicyFeature, value: Any) -> torch.Tensor:
        if feature.type == FeatureType.VISUAL:
            c, h, w = feature.shape
            if not isinstance(value, np.ndarray) or value.dtype != np.uint8 or value.ndim != 3 \
                    or value.shape[-1] != c:
                shown = f"{value.dtype} {list(value.shape)}" if isinstance(value, np.ndarray) \
                    else type(value).__name__
                raise BadRequest(f"`{key}` must be a uint8 frame (H, W, {c}), got {shown}")
            image = torch.from_numpy(value).permute(2, 0, 1)[None].float() / 255  # (1, C, H, W)
            if tuple(image.shape[2:]) != (h, w):
                image = F.interpolate(image, size=(h, w), mode="bilinear", antialias=True,
                                      align_corners=False)
            return image.to(self.device)
        if not isinstance(value, np.ndarray) or value.dtype.kind not in "iuf" \
                or value.shape != tuple(feature.shape):
            shown = f"{value.dtype} {list(value.shape)}" if isinstance(value, np.ndarray) \
                else type(value).__name__
            raise BadRequest(f"`{key}` must be a float array of shape {list(feature.shape)}, "
                             f"got {shown}")
        return torch.from_numpy(value.astype(np.float32))[None].to(self.device)  # (1, D)

    def observation(self, message: Any) -> dict[str, Any]:
        """The batch of one (LeRobot's names, images float CHW in [0, 1], batch dim 1)."""
        if not isinstance(message, dict):
            raise BadRequest(f"a request must be a map, got {type(message).__name__}")
        missing = [key for key in [*self.cfg.input_features, PROMPT] if key not in message]
        if missing:
            raise BadRequest(f"the request lacks {', '.join(f'`{k}`' for k in missing)}; this "
                             f"policy reads {', '.join([*self.cfg.input_features, PROMPT])}")
        task = message[PROMPT]
        if not isinstance(task, str) or len(task) > MAX_PROMPT:
            raise BadRequest(f"`{PROMPT}` must be an instruction of at most {MAX_PROMPT} "
                             "characters")
        batch = {key: self._tensor(key, f, message[key])
                 for key, f in self.cfg.input_features.items()}
        return {**batch, PROMPT: task}

    def reply(self, message: Any) -> dict[str, Any]:
        """The reply to one unpacked request: the chunk (H, D), every action unnormalised."""
        batch = self.observation(message)
        start = time.perf_counter()
        with self.lock, torch.inference_mode():
            chunk = self.policy.predict_action_chunk(self.preprocessor(batch))
            if chunk.ndim == 2:
                chunk = chunk[None]  # (B, H, D)
            actions = torch.stack([self.postprocessor(chunk[:, i])
                                   for i in range(chunk.shape[1])], dim=1)[0]  # (H, D)
        actions = actions.float().cpu().numpy()
        return {"actions": actions, "server_timing": {
            "infer_ms": 1000 * (time.perf_counter() - start)}}

    def on_connect(self) -> None:
        with self.lock:
            self.policy.reset()  # a new client starts a new episode


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a LeRobot pretrained_model folder (or run folder)")
    parser.add_argument("--host", default="127.0.0.1", help="0.0.0.0 to serve other machines")
    parser.add_argument("--port", type=int, default=8000, help="0: any free port")
    parser.add_argument("--device", default=None, help="cpu, cuda, ... (default: the config's "
                        "device when present, else cpu)")
    parser.add_argument("--name", default=None, help="the model name clients see")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    try:
        server = LeRobotServer(args.checkpoint, device=args.device, name=args.name)
    except Refused as err:
        print(f"refused: {err}", file=sys.stderr, flush=True)
        return 2
    ws = server.server(args.host, args.port)
    port = ws.socket.getsockname()[1]
    meta = server.metadata
    print(f"serving {meta['policy']} ({meta['type']}, chunks of {meta['action_horizon']}) "
          f"from {args.checkpoint}; reads {', '.join(meta['input_features'])}, {PROMPT}",
          flush=True)
    print(f"use it as   remote:ws://{args.host}:{port}", flush=True)
    try:
        ws.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        ws.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
