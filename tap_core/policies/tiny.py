"""A tiny, randomly initialised Qwen2.5-VL + FAST folder, built offline, for tests and the bench.

`write_tiny_qwen(folder)` writes what `qwen_fast:FOLDER` loads, in the authors' layout:
config.json (model_type qwen2_5_vl) + model.safetensors + generation_config.json, the Qwen
processor files (tokenizer.json with Qwen's special-token ids and the 2048 `<robot_action_i>`
tokens at 151665..153712, preprocessor_config.json, chat_template), norm_stats.json (key
`bridge_orig`) and `fast/` (a FAST tokenizer fitted on sim-like normalised actions).

The text tokenizer is byte-level with no merges (ids 0..255), filler tokens up to 151642 so that
Qwen's ids hold, then Qwen's special tokens and the action tokens: 153713 ids in all. The model's
embedding has as many rows (hidden 64: about 10M parameters, tied with the LM head).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers
from tokenizers.pre_tokenizers import ByteLevel

from tap_core.policies.fast import FastTokenizer

ACTION_TOKEN_MIN, N_ACTION_TOKENS = 151665, 2048
VOCAB_SIZE = ACTION_TOKEN_MIN + N_ACTION_TOKENS  # 153713
QWEN_SPECIALS = {151643: "<|endoftext|>", 151644: "<|im_start|>", 151645: "<|im_end|>",
                 151646: "<|object_ref_start|>", 151647: "<|object_ref_end|>",
                 151648: "<|box_start|>", 151649: "<|box_end|>", 151650: "<|quad_start|>",
                 151651: "<|quad_end|>", 151652: "<|vision_start|>", 151653: "<|vision_end|>",
                 151654: "<|vision_pad|>", 151655: "<|image_pad|>", 151656: "<|video_pad|>"}
# Qwen2-VL's chat template, reduced to what a VLA prompt uses (images and text in user turns)
CHAT_TEMPLATE = (
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}"
    "{{ message['content'] }}<|im_end|>\n{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'text' %}{{ content['text'] }}{% endif %}{% endfor %}"
    "<|im_end|>\n{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n"
    "{% endif %}")
TINY_TEXT = dict(vocab_size=VOCAB_SIZE, hidden_size=64, intermediate_size=128,
                 num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2,
                 max_position_embeddings=4096, tie_word_embeddings=True,
                 rope_parameters={"rope_type": "default", "rope_theta": 1e6,
                                  "mrope_section": [2, 3, 3]})
TINY_VISION = dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2,
                   out_hidden_size=64, patch_size=14, spatial_merge_size=2,
                   temporal_patch_size=2, window_size=112, fullatt_block_indexes=[1])


def qwen_tokenizer():
    """The tiny folder's text tokenizer (a `tokenizers.Tokenizer`, Qwen's ids for specials)."""
    vocab = {c: i for i, c in enumerate(sorted(ByteLevel.alphabet()))}
    for i in range(len(vocab), min(QWEN_SPECIALS)):
        vocab[f"<|unused_{i}|>"] = i
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    specials = [QWEN_SPECIALS.get(i, f"<|extra_{i}|>") for i in range(151643, ACTION_TOKEN_MIN)]
    tok.add_special_tokens([AddedToken(s, special=True, normalized=False) for s in specials])
    tok.add_tokens([AddedToken(f"<robot_action_{i}>", special=False, normalized=False)
                    for i in range(N_ACTION_TOKENS)])
    assert tok.get_vocab_size() == VOCAB_SIZE and tok.token_to_id("<|image_pad|>") == 151655
    return tok


def sim_like_actions(n: int = 400, seed: int = 0) -> np.ndarray:
    """Normalised WidowX-like actions (n, 7) in [-1, 1]: smooth random translations and
    rotations, a gripper that is mostly open (+1) or closed (-1)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 8 * np.pi, n)[:, None]
    phase = rng.uniform(0, 2 * np.pi, (1, 6))
    arm = 0.6 * np.sin(t * rng.uniform(0.5, 1.5, (1, 6)) + phase) + rng.normal(0, 0.15, (n, 6))
    grip = np.where(np.sin(t[:, 0] / 3) > 0, 1.0, -1.0)[:, None]
    return np.clip(np.concatenate([arm, grip], axis=1), -1.0, 1.0)


def tiny_norm_stats() -> dict:
    """norm_stats.json in NORA's layout; Bridge-like q01 / q99 (gripper 0 .. 1)."""
    q01 = [-0.03, -0.04, -0.03, -0.08, -0.09, -0.15, 0.0]
    q99 = [0.03, 0.04, 0.04, 0.08, 0.09, 0.15, 1.0]
    return {"bridge_orig": {"action": {"q01": q01, "q99": q99, "mean": [0.0] * 7,
                                       "std": [0.01] * 7,
                                       "mask": [True] * 6 + [False]}}}


def write_tiny_qwen(folder: str | Path, *, seed: int = 0, fast_vocab: int = 400) -> Path:
    """Write the tiny Qwen2.5-VL FAST folder (about 45 MB, mostly the embedding); returns it."""
    from transformers import (  # heavy: transformers
        PreTrainedTokenizerFast,
        Qwen2_5_VLConfig,
        Qwen2_5_VLForConditionalGeneration,
        Qwen2VLImageProcessorPil,
    )

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    config = Qwen2_5_VLConfig(text_config=dict(TINY_TEXT), vision_config=dict(TINY_VISION),
                              image_token_id=151655, video_token_id=151656,
                              vision_start_token_id=151652, vision_end_token_id=151653,
                              tie_word_embeddings=True)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Qwen2_5_VLForConditionalGeneration(config).eval()
    model.generation_config.eos_token_id = 151645
    model.generation_config.pad_token_id = 151643
    model.generation_config.do_sample = False
    model.save_pretrained(folder)
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=qwen_tokenizer(), eos_token="<|im_end|>",
                                        pad_token="<|endoftext|>", padding_side="left")
    tokenizer.chat_template = CHAT_TEMPLATE
    tokenizer.save_pretrained(folder)
    # (Qwen2_5_VLProcessor itself cannot be built here: transformers 5 requires its video
    # processor, which needs torchvision; the image processor alone does not)
    Qwen2VLImageProcessorPil().save_pretrained(folder)
    (folder / "norm_stats.json").write_text(json.dumps(tiny_norm_stats(), indent=1))
    actions = sim_like_actions(seed=seed)
    fast = FastTokenizer.fit([a[None] for a in actions], scale=10.0, vocab_size=fast_vocab,
                             time_horizon=1, action_dim=7)
    fast.save(folder / "fast")
    return folder


__all__ = ["write_tiny_qwen", "qwen_tokenizer", "sim_like_actions", "tiny_norm_stats",
           "ACTION_TOKEN_MIN", "N_ACTION_TOKENS", "VOCAB_SIZE", "CHAT_TEMPLATE", "TINY_TEXT",
           "TINY_VISION"]
