"""The Qwen2.5-VL FAST adapter on the tiny model: ms per action and per Grad-CAM map, and the
FLOP counts beside them (`tap bench --only adapter`).

`bench_qwen_tiny()` builds the tiny folder (tap_core.policies.tiny) in a temporary directory,
loads it through `load_policy("qwen_fast:...")` and reports, at 224 x 224 on one frame:

- adapter.qwen_tiny_ms_per_action: median wall time of `predict` (Stage 2 prompt), ms;
- adapter.qwen_tiny_gradcam_ms: median wall time of one Grad-CAM map (Stage 2, action_direction);
- adapter.qwen_tiny_flops_per_action: FLOPs of one `predict` (torch's FlopCounterMode: matmuls
  and convolutions, 2 per multiply-add), with its parts: vision tower, prompt (prefill) and
  decode steps (each with the LM head on one position, as generate runs it), the token counts, so that a README can scale the numbers to 3B:
  FLOPs ~ 2 x parameters x tokens for the linear layers, plus attention.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from tap_core.bench import BenchOptions
from tap_core.policies.attribution import gradcam
from tap_core.policies.base import load_policy
from tap_core.policies.tiny import write_tiny_qwen


def _median_ms(fn, rounds: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def count_flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def bench_qwen_tiny(rounds: int = 5, folder: str | Path | None = None, seed: int = 0
                    ) -> dict[str, float]:
    """See the module docstring. `folder`: an existing tiny folder (else one is built)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(folder) if folder else write_tiny_qwen(Path(tmp) / "tiny-qwen", seed=seed)
        policy = load_policy(f"qwen_fast:{path}")
        rng = np.random.default_rng(seed)
        rgb = rng.integers(0, 256, (1, 224, 224, 3), dtype=np.uint8)
        text = ["put the carrot on the plate"]
        ms_action = _median_ms(lambda: policy.predict(rgb, instruction=text), rounds)
        ms_cam = _median_ms(lambda: gradcam(policy, rgb, instruction=text), rounds)
        total = count_flops(lambda: policy.predict(rgb, instruction=text))
        x, _, _, prompts = policy._goal_parts(rgb, text, None)
        pv, grid = policy.preprocess.pixel_values(x)
        with torch.inference_mode():
            vision = count_flops(lambda: policy.model.model.visual(pv, grid_thw=grid))
            tokens = policy.generate_tokens(x, None, prompts)
            inputs = policy.model_inputs(x, None, prompts)
            prefill = count_flops(lambda: policy.model(**inputs, logits_to_keep=1))
        model = policy.model
        n_vision = sum(p.numel() for p in model.model.visual.parameters())
        n_embed = model.model.language_model.embed_tokens.weight.numel()
        n_lm = sum(p.numel() for p in model.model.language_model.parameters()) - n_embed
        return {
            "adapter.qwen_tiny_ms_per_action": ms_action,
            "adapter.qwen_tiny_gradcam_ms": ms_cam,
            "adapter.qwen_tiny_flops_per_action": float(total),
            "adapter.qwen_tiny_vision_flops": float(vision),
            "adapter.qwen_tiny_prefill_flops": float(prefill),
            "adapter.qwen_tiny_decode_flops": float(total - prefill),
            "adapter.qwen_tiny_prompt_tokens": float(len(prompts[0])),
            "adapter.qwen_tiny_action_tokens": float(len(tokens[0])),
            "adapter.qwen_tiny_vision_params": float(n_vision),
            "adapter.qwen_tiny_lm_params_no_embedding": float(n_lm),
            "adapter.qwen_tiny_lm_head_params": float(model.lm_head.weight.numel()),
        }


__all__ = ["bench_qwen_tiny", "count_flops"]


def bench(opts: BenchOptions) -> dict[str, float]:
    """`adapter.qwen_tiny_ms_per_action`, `adapter.qwen_tiny_gradcam_ms`, ..."""
    return bench_qwen_tiny(rounds=2 if opts.quick else 5)
