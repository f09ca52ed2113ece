"""The `hidden` layer of a `qwen_fast:` policy (tap_core.policies.qwen): the VLM's last hidden
state, the language model's final norm's output (what the LM head reads; `hidden_states[-1]`),
mean-pooled over the prompt's tokens (image and instruction; left padding left out), one row
per frame. The failure forecast reads the same rows (tap_core.forecast.features); this module
is their one owner.

Read and edited by forward hooks, so an edit reaches the FAST action tokens through the model's
own generation: an edit maps a frame's pooled row to a new one, and the difference is added to
the final norm's output at every position of the prompt and of each generated token, so the LM
head reads the edited state when it picks each action token. A splice of a dictionary's
reconstruction, a steering vector (alpha x a feature's direction) and an ablation are such
edits. The shift is computed on the prompt's pass and kept for the generated tokens that follow.

The goal follows the forecast's rule: the instruction when the policy reads one and there is
one, else the next frame (a Stage 1 policy)."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

from tap_core.errors import AnalysisError
from tap_core.policies.qwen import resize_frames

HIDDEN = "hidden"
Edit = Callable[[torch.Tensor], torch.Tensor]  # pooled rows (B, d) -> edited rows (B, d)


def final_norm(policy: Any) -> torch.nn.Module:
    """The language model's final norm of a Qwen2.5-VL policy (its output: the last hidden
    state)."""
    try:
        return policy.model.model.language_model.norm
    except AttributeError as err:
        raise AnalysisError(f"{getattr(policy, 'name', policy)!r} has no Qwen2.5-VL language "
                            "model with a final norm to read the hidden state of") from err


def width(policy: Any) -> int:
    """The hidden state's width."""
    return int(final_norm(policy).weight.shape[-1])


def reads_text(policy: Any, instruction: str | None) -> bool:
    """Whether the prompt is the instruction (else the next frame); AnalysisError when the
    policy reads neither of what there is."""
    if "instruction" in policy.conditioning and (instruction or "").strip():
        return True
    if "next_obs" not in policy.conditioning:
        raise AnalysisError(f"{policy.name}: its hidden state needs the episode's instruction; "
                            "this episode has none")
    return False


def inputs(policy: Any, frames: np.ndarray, instruction: str | None,
           next_frames: np.ndarray | None = None):
    """(x, next_x, prompts) of uint8 frames (B, H, W, 3) and their goal: the instruction, or
    (a policy that reads no text, or no instruction) the next frames."""
    def tensor(f: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(resize_frames(np.ascontiguousarray(f), policy.input_size))
        return x.permute(0, 3, 1, 2).float().div_(255.0).to(policy.device)

    if reads_text(policy, instruction):
        return tensor(frames), None, [policy.prompt_ids("instruction", instruction)] * len(frames)
    if next_frames is None or len(next_frames) != len(frames):
        raise AnalysisError(f"{policy.name} reads the next frame: give one per frame")
    return tensor(frames), tensor(next_frames), [policy.prompt_ids("next_obs")] * len(frames)


@contextmanager
def hooked(policy: Any, edit: Edit | None = None, seen: list[torch.Tensor] | None = None
           ) -> Iterator[None]:
    """Within the block, each of the model's passes over a prompt pools the last hidden state
    over the prompt's tokens, appends the pooled rows as the LM head reads them (edited) to
    `seen`, and adds `edit(pooled) - pooled` to every position; a one-token pass (generation)
    gets the last prompt's shift. The edit runs on CPU float32 rows."""
    state: dict[str, Any] = {"mask": None, "shift": None}

    def pre(_module, _args, kwargs):
        state["mask"] = kwargs.get("attention_mask")

    def post(_module, _inputs, out: torch.Tensor) -> torch.Tensor:
        if out.shape[1] == 1 and state["shift"] is not None:
            return out + state["shift"] if edit is not None else out
        mask = state["mask"]
        if mask is None or mask.ndim != 2 or mask.shape[1] != out.shape[1]:
            mask = torch.ones(out.shape[:2], device=out.device)
        m = mask.unsqueeze(-1).to(torch.float32)
        pooled = ((out.float() * m).sum(1) / m.sum(1).clamp_min(1.0)).cpu()
        after = pooled if edit is None else edit(pooled).float()
        if seen is not None:
            seen.append(after.detach().clone())
        if edit is None:
            state["shift"] = 0
            return out
        state["shift"] = (after - pooled).to(out.device, out.dtype)[:, None, :]
        return out + state["shift"]

    handles = [policy.model.register_forward_pre_hook(pre, with_kwargs=True),
               final_norm(policy).register_forward_hook(post)]
    try:
        yield
    finally:
        for h in handles:
            h.remove()


@torch.inference_mode()
def pooled(policy: Any, x: torch.Tensor, next_x: torch.Tensor | None,
           prompts: Sequence[Sequence[int]]) -> torch.Tensor:
    """The pooled last hidden state (B, d) of one forward over the prompts, no generation."""
    seen: list[torch.Tensor] = []
    with hooked(policy, seen=seen):
        policy.model(**policy.model_inputs(x, next_x, prompts), logits_to_keep=1)
    return seen[0]


def generate(policy: Any, x: torch.Tensor, next_x: torch.Tensor | None,
             prompts: list[list[int]], edit: Edit | None = None
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """The pooled rows (B, d) the LM head read (edited, with `edit`) and the first action of
    each greedy FAST chunk generated from them, normalised to [-1, 1] (B, action_dim)."""
    seen: list[torch.Tensor] = []
    with hooked(policy, edit, seen):
        chunks = policy.decode_tokens(policy.generate_tokens(x, next_x, prompts))
    return seen[0], torch.as_tensor(np.asarray(chunks)[:, 0], dtype=torch.float32)


def frames_hidden(policy: Any, frames: np.ndarray, instruction: str | None,
                  batch: int = 8) -> np.ndarray:
    """The pooled last hidden state (T, d) on frames 0 .. T-1 of an episode's T+1 frames, with
    its instruction (or, a policy that reads no text, each next frame): one forward per frame,
    no generation."""
    frames = np.asarray(frames)
    reads_text(policy, instruction)
    out = []
    for s in range(0, len(frames) - 1, batch):
        hi = min(s + batch, len(frames) - 1)
        x, nxt, prompts = inputs(policy, frames[s:hi], instruction, frames[s + 1: hi + 1])
        out.append(pooled(policy, x, nxt, prompts).numpy())
    return np.concatenate(out).astype(np.float32)
