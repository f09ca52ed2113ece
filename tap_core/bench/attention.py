"""Benchmarks of attribution: Grad-CAM per frame, against pytorch-grad-cam where installed."""

from __future__ import annotations

import copy
import importlib
import sys
import time
import types

import numpy as np
import torch
from torch import nn

from tap_core.attention.gradcam import ActionScalar, AttentionConfig, gradcam
from tap_core.bench import BenchOptions
from tap_core.model import TapConfig, TapPolicy

# the layer and target pytorch-grad-cam hooks below, so both sides do the same work
SAME_AS_LIB = AttentionConfig(layer="feature_layer", target="action_direction")


# ----------------------------------------------------------------------------- bench
def _median_ms(fns: dict[str, object], rounds: int) -> dict[str, float]:
    """Median wall time (ms) of each function, measured in interleaved rounds so that a
    neighbour's load on a shared machine hits every candidate alike."""
    for fn in fns.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for key, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[key].append((time.perf_counter() - t0) * 1e3)
    return {k: float(np.median(v)) for k, v in times.items()}


def _forward_backward(policy: TapPolicy, obs, nxt, ids) -> None:
    policy.zero_grad(set_to_none=True)
    ActionScalar(policy, "action_direction")(obs, nxt, ids).sum().backward()


def bench(args: BenchOptions) -> dict[str, float]:
    """Grad-CAM cost per frame at the default config for both stages, against the model's own
    forward+backward on the same frames (overhead ratio), and pytorch-grad-cam if present."""
    quick = args.quick
    rounds, batch = (3, 8) if quick else (15, 16)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        stage1, stage2 = TapPolicy(TapConfig()).eval(), TapPolicy(TapConfig()).eval()
        size = stage1.cfg.image_size
        obs, nxt = torch.rand(batch, 3, size, size), torch.rand(batch, 3, size, size)
    text = ["put the carrot on the plate"] * batch
    ids = stage2.encode_instruction(text)
    fns = {
        "s1": lambda: gradcam(stage1, obs, next_obs=nxt, config=SAME_AS_LIB),
        "s2": lambda: gradcam(stage2, obs, instruction=text, config=SAME_AS_LIB),
        "fb1": lambda: _forward_backward(stage1, obs, nxt, None),
        "fb2": lambda: _forward_backward(stage2, obs, None, ids),
        "one": lambda: gradcam(stage2, obs[:1], instruction=text[:1], config=SAME_AS_LIB),
    }
    lib = _gradcam_lib(copy.deepcopy(stage2), ids)  # a copy: the library leaves hooks on it
    if lib is not None:
        fns["lib"] = lambda: lib(input_tensor=obs, targets=None)
    ms = _median_ms(fns, rounds)
    out = {
        "attention.stage1_ms_per_frame": ms["s1"] / batch,
        "attention.stage2_ms_per_frame": ms["s2"] / batch,
        "attention.both_stages_ms_per_frame": (ms["s1"] + ms["s2"]) / batch,
        "attention.model_fwd_bwd_ms_per_frame": (ms["fb1"] + ms["fb2"]) / 2.0 / batch,
        "attention.overhead_ratio": (ms["s1"] + ms["s2"]) / (ms["fb1"] + ms["fb2"]),
        "attention.stage2_single_frame_ms": ms["one"],
    }
    if lib is not None:
        out["attention.gradcam_lib_ms_per_frame"] = ms["lib"] / batch
        out["attention.stage2_vs_gradcam_lib"] = ms["s2"] / ms["lib"]
    return out


def _gradcam_lib(policy: TapPolicy, ids: torch.Tensor):
    """pytorch-grad-cam's GradCAM on the Stage 2 policy (same target and layer), or None."""
    cam_cls = _import_gradcam_lib()
    if cam_cls is None:
        return None

    class Wrapped(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.scalar = ActionScalar(policy, "action_direction")

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.scalar(x, None, ids[: x.shape[0]])[:, None]  # (B, 1)

    return cam_cls(model=Wrapped().eval(), target_layers=[policy.phi.feature_layer])


def _import_gradcam_lib():
    """pytorch_grad_cam.GradCAM. Its package imports torchvision at module level for helpers
    GradCAM does not use; without torchvision (it breaks beside the CPU torch wheel) those
    names are stubbed for the import only."""
    try:
        importlib.import_module("torchvision")
        from pytorch_grad_cam import GradCAM  # optional: imported beside torchvision or its stubs
        return GradCAM
    except ImportError:
        pass
    stubs = {}
    for name in ("torchvision", "torchvision.transforms", "torchvision.transforms.functional"):
        stubs[name] = types.ModuleType(name)
    for attr in ("Compose", "Normalize", "ToTensor"):
        setattr(stubs["torchvision.transforms"], attr, object)
    stubs["torchvision.transforms.functional"].resize = None
    stubs["torchvision"].transforms = stubs["torchvision.transforms"]
    stubs["torchvision.transforms"].functional = stubs["torchvision.transforms.functional"]
    sys.modules.update(stubs)
    try:
        from pytorch_grad_cam import GradCAM  # optional: imported beside torchvision or its stubs
        return GradCAM
    except ImportError:
        return None
    finally:
        for name in stubs:
            sys.modules.pop(name, None)
