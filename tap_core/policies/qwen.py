"""The authors' model class: Qwen2.5-VL emitting FAST action tokens (NORA / TAP), spec kind
`qwen_fast`, loaded from a local folder only (`local_files_only=True`, nothing downloaded).

    qwen_fast:/models/tap-3b[?fast=DIR&unnorm_key=bridge_orig&device=cpu&dtype=float32
                              &size=224&time_horizon=1&action_dim=7&constrained=1&name=...]

The folder holds the model (config.json with model_type qwen2_5_vl, safetensors shards,
generation_config.json), the Qwen tokenizer (tokenizer.json / tokenizer_config.json), its chat
template (tokenizer_config.json, chat_template.jinja or chat_template.json),
preprocessor_config.json, and norm_stats.json (OpenVLA / NORA layout). The FAST tokenizer is
`?fast=DIR`, else `DIR/fast` or `DIR/fast_tokenizer` (physical-intelligence/fast's layout, see
`tap_core.policies.fast`). NORA and TAP decode with time_horizon 1 and action_dim 7; so do the
defaults here (predict returns the first action of a longer chunk; predict_chunk all of it).

Prompt, as the authors build it: one user turn of [image(s), text] through the chat template
with the generation prompt. Stage 1 (next_obs given): the current and the next image and an
empty text; Stage 2 (instruction given): the current image and the instruction. Images are
resized to size x size (224, PIL bicubic, as qwen_vl_utils does), then rescaled, normalised
and patchified exactly as Qwen2VLImageProcessor does (checked equal in the tests; done here in
torch so that the same path is differentiable). The processor class itself is not used:
transformers 5 builds Qwen2_5_VLProcessor only with its video processor, which needs torchvision.

Decoding: greedy. By default (`constrained=1`) each step may only pick an action token that
FAST's vocabulary knows and that keeps the string within time_horizon x action_dim
coefficients, <|im_end|> only once exactly that many are spelled, and a row stops there (a
trained model that emits well-formed actions decodes the same either way); `constrained=0` is NORA's unconstrained generate (then
only the ids in 151665..153712 are kept). Ids minus 151665 -> FAST decode -> [-1, 1] ->
unnormalise with q01 / q99 of `unnorm_key` (every dimension, NORA's formula; Bridge's gripper
comes out in [0, 1], 1 = open). A token string of the wrong length gives a zero action, as in
FAST, counted in `decode_failures`.

Attribution hooks the vision tower `model.model.visual`, whose `pooler_output` lists merged
tokens in natural row-major order (the merger's own output is in window order once an image
spans several windows: 224 px is four). Merged token k of an image is the 28 x 28 block at row
k // (W / 28), column k % (W / 28); Stage 1 concatenates the current then the next image per
sample, so `to_grid` keeps each sample's first image: (B, C, H / 28, W / 28).

The differentiable action behind the gradient targets is a first-order expected action under
the teacher-forced token distribution: with the greedy tokens g_1..g_P and a(g) their decoded
action, E[a] = a(g) + sum_j sum_v p_j(v) (a(g with g_j := v) - a(g)), where p_j is the softmax
of the action-token logits at position j (teacher-forced on g), over the tokens v that keep the
string decodable. Its value at the greedy decode is near a(g), it moves with every logit the
way the decoded action would, and it gives Grad-CAM the same targets as the native policy
(action_direction, translation_norm, gripper, dim:k) in normalised [-1, 1] or env units.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from scipy.fft import idct

from tap_core.errors import AnalysisError, CheckpointError, ConfigError
from tap_core.policies.base import (
    EITHER,
    AttributionSpec,
    PolicyInputError,
    as_instructions,
    as_uint8_frames,
    check_goal,
    exclusive,
    is_qwen_fast_folder,
    register_kind,
)
from tap_core.policies.fast import FastTokenizer, load_norm_stats, unnormalize

ACTION_TOKEN_MIN, ACTION_TOKEN_MAX = 151665, 153712  # <robot_action_0> .. <robot_action_2047>
IMAGE_PAD, END = "<|image_pad|>", "<|im_end|>"
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


# ----------------------------------------------------------------------------- images
@dataclass(frozen=True)
class VisionPreprocess:
    """Qwen2-VL's image preprocessing (rescale, normalise, patchify) in torch."""

    image_mean: tuple[float, float, float] = (0.48145466, 0.4578275, 0.40821073)
    image_std: tuple[float, float, float] = (0.26862954, 0.26130258, 0.27577711)
    patch_size: int = 14
    merge_size: int = 2
    temporal_patch_size: int = 2

    @classmethod
    def from_folder(cls, folder: Path) -> VisionPreprocess:
        path = folder / "preprocessor_config.json"
        if not path.is_file():
            return cls()
        cfg = json.loads(path.read_text())
        keys = ("image_mean", "image_std", "patch_size", "merge_size", "temporal_patch_size")
        return cls(**{k: (tuple(cfg[k]) if isinstance(cfg[k], list) else cfg[k])
                      for k in keys if k in cfg})

    @property
    def factor(self) -> int:
        return self.patch_size * self.merge_size  # 28: side of one merged token

    def pixel_values(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (N, 3, H, W) in [0, 1] -> (pixel_values (N * gh * gw, 3 * T * p * p),
        image_grid_thw (N, 3)), in the processor's patch order (2 x 2 merge units together)."""
        n, c, h, w = x.shape
        p, m, t = self.patch_size, self.merge_size, self.temporal_patch_size
        if h % self.factor or w % self.factor:
            raise PolicyInputError(f"image {h}x{w} is not a multiple of {self.factor}")
        mean = torch.tensor(self.image_mean, dtype=x.dtype, device=x.device)[:, None, None]
        std = torch.tensor(self.image_std, dtype=x.dtype, device=x.device)[:, None, None]
        z = (x - mean) / std
        gh, gw = h // p, w // p
        z = z.reshape(n, c, gh // m, m, p, gw // m, m, p)
        z = z.permute(0, 2, 5, 3, 6, 1, 4, 7)  # (n, gh/m, gw/m, m, m, C, p, p)
        z = z.unsqueeze(6).expand(*z.shape[:6], t, p, p)  # temporal copies of the still image
        pv = z.reshape(n * gh * gw, c * t * p * p)
        grid = torch.tensor([[1, gh, gw]] * n, dtype=torch.long, device=x.device)
        return pv, grid


def resize_frames(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """uint8 (B, H, W, 3) -> (B, size[0], size[1], 3) with PIL bicubic (qwen_vl_utils' resize)."""
    if tuple(frames.shape[1:3]) == tuple(size):
        return frames
    return np.stack([np.asarray(Image.fromarray(f).resize((size[1], size[0]), Image.BICUBIC))
                     for f in frames])


# ----------------------------------------------------------------------------- goal
@dataclass
class QwenGoal:
    """What the attribution forward needs beside o_t: next frames or prompts, greedy tokens,
    and the decoded-action table of one-token substitutions."""

    kind: str  # "next_obs" or "instruction"
    next_x: torch.Tensor | None  # (B, 3, h, w) float, Stage 1
    prompts: list[list[int]]  # per sample: prompt token ids (image pads expanded)
    tokens: list[list[int]]  # per sample: greedy FAST ids (0-based)
    base: torch.Tensor  # (B, 7) decoded greedy action, normalised
    delta: list[torch.Tensor]  # per sample: (P_b, V, 7) a(g with g_j := v) - a(g)
    valid: list[torch.Tensor]  # per sample: (P_b, V) bool, substitution decodes

    def slice(self, sl: slice) -> QwenGoal:
        return QwenGoal(self.kind, None if self.next_x is None else self.next_x[sl],
                        self.prompts[sl], self.tokens[sl], self.base[sl], self.delta[sl],
                        self.valid[sl])


# ----------------------------------------------------------------------------- policy

def _checked_device(device: str) -> str:
    """`cpu`, or a CUDA device this machine has (ConfigError names the ones there are)."""
    text = str(device)
    if text == "cpu":
        return text
    m = re.fullmatch(r"cuda(?::(\d{1,2}))?", text)
    count = torch.cuda.device_count()
    if m is None or not count or int(m.group(1) or 0) >= count:
        there = ["cpu", *(f"cuda:{i}" for i in range(count))]
        raise ConfigError(f"device {text!r} is not one this machine has; choose from "
                          f"{', '.join(there)}")
    return text

class QwenFastPolicy:
    """A Qwen2.5-VL FAST VLA (NORA / TAP) as a `Policy`."""

    def __init__(self, model, tokenizer, fast: FastTokenizer, q01, q99, *,
                 chat_template: str | None = None, preprocess: VisionPreprocess | None = None,
                 size: int | tuple[int, int] = 224, name: str = "qwen_fast",
                 conditioning: frozenset[str] = EITHER, constrained: bool = True):
        self.model = model.eval()
        self.tokenizer = tokenizer
        self.fast = fast
        self.q01 = np.asarray(q01, dtype=np.float64)
        self.q99 = np.asarray(q99, dtype=np.float64)
        if self.q01.shape != (fast.action_dim,):
            raise ConfigError(f"norm stats have {self.q01.shape[0]} dimensions but FAST decodes "
                              f"action_dim {fast.action_dim}")
        self.chat_template = chat_template
        self.preprocess = preprocess or VisionPreprocess()
        self.input_size = (size, size) if isinstance(size, int) else tuple(size)
        if self.input_size[0] % self.preprocess.factor or self.input_size[1] % self.preprocess.factor:
            raise ConfigError(f"size {self.input_size} must be a multiple of "
                              f"{self.preprocess.factor} (patch {self.preprocess.patch_size} x "
                              f"merge {self.preprocess.merge_size})")
        self.name = name
        self.conditioning = frozenset(conditioning)
        self.constrained = bool(constrained)
        self.n_action = min(fast.vocab_size, fast.bpe.get_vocab_size(),
                            ACTION_TOKEN_MAX - ACTION_TOKEN_MIN + 1)
        self.image_token_id = self._token_id(IMAGE_PAD)
        self.end_id = self._token_id(END)
        self.pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else self.end_id
        self.decode_failures = 0  # token strings of the wrong length so far (zero actions)
        self._prompt_cache: dict[tuple[str, str], list[int]] = {}
        self._token_text = None

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_pretrained(cls, folder: str | os.PathLike, *, fast: str | os.PathLike | None = None,
                        unnorm_key: str | None = "bridge_orig", device: str = "cpu",
                        dtype: str | None = None, size: int = 224, time_horizon: int = 1,
                        action_dim: int = 7, constrained: bool = True,
                        name: str | None = None) -> QwenFastPolicy:
        from transformers import AutoTokenizer, Qwen2_5_VLForConditionalGeneration  # heavy

        folder = Path(folder)
        if not is_qwen_fast_folder(folder):
            raise CheckpointError(f"{folder} is not a Qwen2.5-VL FAST folder: it needs "
                                  "config.json with model_type 'qwen2_5_vl' and norm_stats.json")
        fast_dir = Path(fast) if fast else next(
            (folder / d for d in ("fast", "fast_tokenizer") if (folder / d).is_dir()), None)
        if fast_dir is None:
            raise ConfigError(f"no FAST tokenizer for {folder}: put physical-intelligence/fast's "
                              "files in its fast/ subfolder or name the folder with "
                              "?fast=/path/to/fast")
        fast_tok = FastTokenizer.load(fast_dir, time_horizon=time_horizon, action_dim=action_dim)
        q01, q99 = load_norm_stats(folder / "norm_stats.json", unnorm_key)
        if dtype is None:
            dtype = "float32" if str(device).startswith("cpu") else "bfloat16"
        if dtype not in DTYPES:
            raise ConfigError(f"dtype {dtype!r} is not one of {', '.join(DTYPES)}")
        device = _checked_device(device)
        if not any(folder.glob("*.safetensors")):
            raise CheckpointError(f"{folder} holds no *.safetensors weights; the workbench loads "
                                  "weights only through safetensors (never a pickled .bin)")
        try:
            model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
                folder, local_files_only=True, dtype=DTYPES[dtype], use_safetensors=True
            ).to(device)
            tokenizer = AutoTokenizer.from_pretrained(folder, local_files_only=True)
        except (OSError, ValueError, RuntimeError, KeyError, TypeError) as err:
            raise CheckpointError(f"cannot load the Qwen2.5-VL model in {folder}: "
                                  f"{str(err).splitlines()[0][:300]}") from err
        template = getattr(tokenizer, "chat_template", None) or _read_template(folder)
        if not template:
            raise CheckpointError(f"{folder} has no chat template (tokenizer_config.json, "
                                  "chat_template.jinja or chat_template.json)")
        return cls(model, tokenizer, fast_tok, q01, q99, chat_template=template,
                   preprocess=VisionPreprocess.from_folder(folder), size=int(size),
                   name=name or folder.name, constrained=constrained)

    def _token_id(self, token: str) -> int:
        tid = self.tokenizer.convert_tokens_to_ids(token)
        if tid is None or tid == self.tokenizer.unk_token_id:
            raise CheckpointError(f"the tokenizer has no {token} token: not a Qwen2.5-VL tokenizer")
        return int(tid)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.model.parameters()).dtype

    def __repr__(self) -> str:
        return (f"QwenFastPolicy({self.name!r}, size={self.input_size}, "
                f"fast=T{self.fast.time_horizon}xD{self.fast.action_dim})")

    # ------------------------------------------------------------------ prompts
    @property
    def tokens_per_image(self) -> int:
        f = self.preprocess.factor
        return (self.input_size[0] // f) * (self.input_size[1] // f)

    def prompt_ids(self, kind: str, text: str = "") -> list[int]:
        """Token ids of one prompt (image pads expanded to tokens_per_image each)."""
        key = (kind, text)
        if key not in self._prompt_cache:
            images = [{"type": "image"}] * (2 if kind == "next_obs" else 1)
            messages = [{"role": "user",
                         "content": [*images, {"type": "text", "text": text}]}]
            rendered = self.tokenizer.apply_chat_template(
                messages, chat_template=self.chat_template, tokenize=False,
                add_generation_prompt=True)
            n_pads = rendered.count(IMAGE_PAD)
            if n_pads != len(images):
                raise CheckpointError(f"the chat template wrote {n_pads} image placeholders for "
                                      f"{len(images)} images")
            rendered = rendered.replace(IMAGE_PAD, IMAGE_PAD * self.tokens_per_image)
            ids = self.tokenizer(rendered, add_special_tokens=False)["input_ids"]
            self._prompt_cache[key] = list(map(int, ids))
        return list(self._prompt_cache[key])

    def _frames(self, frames, name: str) -> torch.Tensor:
        arr = resize_frames(as_uint8_frames(frames, name), self.input_size)
        return torch.from_numpy(arr).permute(0, 3, 1, 2).float().div_(255.0)

    def _goal_parts(self, rgb, instruction, next_obs):
        """(x, kind, next_x, prompts): resized frames in [0, 1] and the prompt per sample."""
        x = self._frames(rgb, "rgb")
        kind = check_goal(self, x.shape[0], instruction, next_obs)
        next_x = None
        if kind == "next_obs":
            next_x = self._frames(next_obs, "next_obs")
            if next_x.shape != x.shape:
                raise PolicyInputError(f"next_obs has {next_x.shape[0]} frames for "
                                       f"{x.shape[0]} in rgb")
            prompts = [self.prompt_ids(kind)] * x.shape[0]
        else:
            prompts = [self.prompt_ids(kind, t) for t in as_instructions(instruction, x.shape[0])]
        return x.to(self.device), kind, None if next_x is None else next_x.to(self.device), prompts

    def model_inputs(self, x: torch.Tensor, next_x: torch.Tensor | None,
                     sequences: Sequence[Sequence[int]]) -> dict[str, torch.Tensor]:
        """Left-padded model inputs for the frames and the token sequences (prompt [+ tokens])."""
        b = x.shape[0]
        imgs = x if next_x is None else torch.stack([x, next_x], dim=1).flatten(0, 1)
        pixel_values, grid = self.preprocess.pixel_values(imgs)
        length = max(len(s) for s in sequences)
        ids = torch.full((b, length), self.pad_id, dtype=torch.long)
        mask = torch.zeros((b, length), dtype=torch.long)
        for i, s in enumerate(sequences):
            ids[i, length - len(s):] = torch.tensor(list(s), dtype=torch.long)
            mask[i, length - len(s):] = 1
        ids, mask = ids.to(self.device), mask.to(self.device)
        return {"input_ids": ids, "attention_mask": mask,
                "mm_token_type_ids": (ids == self.image_token_id).int() * mask.int(),
                "pixel_values": pixel_values.to(self.dtype), "image_grid_thw": grid}

    # ------------------------------------------------------------------ generation
    def generate_tokens(self, x: torch.Tensor, next_x: torch.Tensor | None,
                        prompts: list[list[int]]) -> list[list[int]]:
        """Greedy FAST ids (0-based) per sample."""
        from transformers import LogitsProcessorList, StoppingCriteriaList  # heavy

        inputs = self.model_inputs(x, next_x, prompts)
        n_coef = self.fast.time_horizon * self.fast.action_dim
        kwargs = {}
        if self.constrained:
            prompt_len = inputs["input_ids"].shape[1]
            kwargs["logits_processor"] = LogitsProcessorList(
                [_ChunkGrammar(self.fast, prompt_len, n_coef, self.n_action, self.end_id)])
            kwargs["stopping_criteria"] = StoppingCriteriaList(
                [_ChunkComplete(self.fast, prompt_len, n_coef)])
        with torch.inference_mode():
            out = self.model.generate(
                **inputs, max_new_tokens=2 * n_coef + 1, do_sample=False, num_beams=1,
                eos_token_id=self.end_id, pad_token_id=self.pad_id, **kwargs)
        new = out[:, inputs["input_ids"].shape[1]:].tolist()
        tokens = []
        for row in new:
            keep = []
            for t in row:
                if t == self.end_id or t == self.pad_id:
                    break
                if ACTION_TOKEN_MIN <= t <= ACTION_TOKEN_MAX:
                    keep.append(t - ACTION_TOKEN_MIN)
            tokens.append(keep)
        return tokens

    def decode_tokens(self, tokens: list[list[int]]) -> np.ndarray:
        """FAST ids per sample -> normalised chunks (B, T, D); wrong lengths give zeros."""
        out = []
        for seq in tokens:
            res = self.fast.decode_one(seq, strict=False)
            self.decode_failures += int(not res.ok)
            out.append(res.actions)
        return np.stack(out)

    def unnormalize(self, actions):
        return unnormalize(actions, self.q01, self.q99)

    def predict_chunk(self, rgb, *, instruction=None, next_obs=None) -> np.ndarray:
        """Actions (B, time_horizon, action_dim) in env units."""
        x, _, next_x, prompts = self._goal_parts(rgb, instruction, next_obs)
        with exclusive(self):
            chunks = self.decode_tokens(self.generate_tokens(x, next_x, prompts))
        return self.unnormalize(chunks).astype(np.float32)

    def predict(self, rgb, *, instruction=None, next_obs=None) -> np.ndarray:
        """Actions (B, 7) in env units: the first action of each decoded chunk."""
        return self.predict_chunk(rgb, instruction=instruction, next_obs=next_obs)[:, 0]

    # ------------------------------------------------------------------ attribution
    def token_texts(self) -> list[str]:
        if self._token_text is None:
            self._token_text = self.fast.token_strings()[: self.n_action]
        return self._token_text

    def substitution_table(self, tokens: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(a(g) (7,), delta (P, V, 7), valid (P, V)) for one greedy sequence g of FAST ids."""
        base = self.fast.decode_one(tokens, strict=False)
        a0 = base.actions[0]
        p, v = len(tokens), self.n_action
        delta = np.zeros((p, v, self.fast.action_dim))
        valid = np.zeros((p, v), dtype=bool)
        if not base.ok:
            return a0, delta, valid
        texts = self.token_texts()
        n = self.fast.time_horizon * self.fast.action_dim
        pieces = [texts[t] for t in tokens]
        for j in range(p):
            head, tail = "".join(pieces[:j]), "".join(pieces[j + 1:])
            for cand in range(v):
                s = head + texts[cand] + tail
                if len(s) != n or "\ufffd" in s:
                    continue
                valid[j, cand] = True
                coeff = np.fromiter(map(ord, s), dtype=np.int64, count=n) + self.fast.min_token
                delta[j, cand] = self._coeff_to_action(coeff) - a0
        return a0, delta, valid

    def _coeff_to_action(self, coeff: np.ndarray) -> np.ndarray:

        c = coeff.reshape(self.fast.time_horizon, self.fast.action_dim) / self.fast.scale
        return idct(c, axis=0, norm="ortho")[0]

    def attribution(self, layer: str | None = None) -> AttributionSpec:
        if layer not in (None, "visual", "model.visual", "model.model.visual"):
            raise AnalysisError(f"unknown layer {layer!r}; the Qwen adapter attributes to the "
                                "vision tower's merged tokens: 'visual'")
        visual = self.model.model.visual
        per_image = self.tokens_per_image
        f = self.preprocess.factor
        gh, gw = self.input_size[0] // f, self.input_size[1] // f

        def inputs(rgb, *, instruction=None, next_obs=None):
            x, kind, next_x, prompts = self._goal_parts(rgb, instruction, next_obs)
            tokens = self.generate_tokens(x, next_x, prompts)
            tables = [self.substitution_table(t) for t in tokens]
            base = torch.tensor(np.stack([t[0] for t in tables]), dtype=torch.float32)
            goal = QwenGoal(kind, next_x, prompts, tokens, base.to(self.device),
                            [torch.tensor(t[1], dtype=torch.float32, device=self.device)
                             for t in tables],
                            [torch.tensor(t[2], device=self.device) for t in tables])
            return x, goal

        def forward(x: torch.Tensor, goal: QwenGoal) -> torch.Tensor:
            seqs = [p + [ACTION_TOKEN_MIN + t for t in g]
                    for p, g in zip(goal.prompts, goal.tokens, strict=True)]
            inp = self.model_inputs(x, goal.next_x, seqs)
            keep = max(len(g) for g in goal.tokens) + 1  # LM head on the last positions only
            logits = self.model(**inp, logits_to_keep=keep).logits  # (B, keep, vocab)
            rows = []
            for i, g in enumerate(goal.tokens):
                a = goal.base[i]
                if g:
                    first = keep - len(g) - 1  # logits at `first + j` predict token g_j
                    lg = logits[i, first:first + len(g), ACTION_TOKEN_MIN:
                                ACTION_TOKEN_MIN + self.n_action].float()  # (P, V)
                    lg = lg.masked_fill(~goal.valid[i], float("-inf"))
                    prob = torch.softmax(lg, dim=-1)
                    prob = torch.nan_to_num(prob, nan=0.0)  # rows with nothing valid
                    a = a + torch.einsum("pv,pvd->d", prob, goal.delta[i])
                rows.append(a)
            return torch.stack(rows)  # (B, 7) normalised

        def select(out) -> torch.Tensor:
            return out.pooler_output if hasattr(out, "pooler_output") else out[1]

        def to_grid(t: torch.Tensor, batch: int) -> torch.Tensor:
            n_img = t.shape[0] // (batch * per_image)
            if n_img < 1 or t.shape[0] != batch * n_img * per_image:
                raise AnalysisError(f"vision output of {t.shape[0]} tokens does not split into "
                                    f"{batch} samples of {per_image}-token images")
            grid = t.reshape(batch, n_img, gh, gw, t.shape[-1])[:, 0]  # o_t: first image
            return grid.permute(0, 3, 1, 2)  # (B, C, gh, gw)

        q01 = torch.tensor(self.q01, dtype=torch.float32, device=self.device)
        q99 = torch.tensor(self.q99, dtype=torch.float32, device=self.device)
        lm = self.model.model.language_model
        cascade = (("lm_head", self.model.lm_head), ("language_model", lm),
                   ("visual.merger", visual.merger), ("visual.blocks", visual.blocks),
                   ("visual.patch_embed", visual.patch_embed))
        return AttributionSpec(module=visual, inputs=inputs, forward=forward, to_grid=to_grid,
                               select=select, to_env=lambda a: unnormalize(a, q01, q99),
                               action_space="normalised", layer="model.visual",
                               cascade=cascade)


class _ChunkGrammar:
    """Logits processor for constrained decoding: only action tokens FAST knows, none that
    would spell more than n coefficients, and <|im_end|> only once exactly n are spelled."""

    def __init__(self, fast: FastTokenizer, prompt_len: int, n: int, n_action: int, end_id: int):
        self.fast, self.prompt_len, self.n = fast, prompt_len, n
        self.n_action, self.end_id = n_action, end_id

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        mask = torch.full_like(scores, float("-inf"))
        for i, row in enumerate(input_ids[:, self.prompt_len:].tolist()):
            ids = [t - ACTION_TOKEN_MIN for t in row if ACTION_TOKEN_MIN <= t <= ACTION_TOKEN_MAX]
            texts = self.fast.bpe.decode_batch([ids + [c] for c in range(self.n_action)],
                                               skip_special_tokens=False)
            ok = torch.tensor([len(t) <= self.n for t in texts], device=scores.device)
            mask[i, ACTION_TOKEN_MIN:ACTION_TOKEN_MIN + self.n_action] = torch.where(
                ok, 0.0, float("-inf"))
            if self.fast.n_coefficients(ids) == self.n:
                mask[i, self.end_id] = 0.0
        return scores + mask


class _ChunkComplete:
    """Stopping criterion: a row is done once its action tokens spell n coefficients."""

    def __init__(self, fast: FastTokenizer, prompt_len: int, n: int):
        self.fast, self.prompt_len, self.n = fast, prompt_len, n

    def __call__(self, input_ids: torch.Tensor, scores, **kwargs) -> torch.Tensor:
        done = []
        for row in input_ids[:, self.prompt_len:].tolist():
            ids = [t - ACTION_TOKEN_MIN for t in row if ACTION_TOKEN_MIN <= t <= ACTION_TOKEN_MAX]
            count = self.fast.n_coefficients(ids) if ids else 0
            done.append(count is not None and count >= self.n)
        return torch.tensor(done, dtype=torch.bool, device=input_ids.device)


def _read_template(folder: Path) -> str | None:
    if (folder / "chat_template.jinja").is_file():
        return (folder / "chat_template.jinja").read_text()
    if (folder / "chat_template.json").is_file():
        return json.loads((folder / "chat_template.json").read_text()).get("chat_template")
    return None


def _flag(value, name: str) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"option {name}={value!r} must be 1 / 0 (true / false)")


def _int(value, name: str) -> int:
    try:
        return int(value)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"option {name}={value!r} must be an integer") from err


@register_kind("qwen_fast")
def load_qwen_fast(path: str, fast: str | None = None, unnorm_key: str = "bridge_orig",
                   device: str = "cpu", dtype: str | None = None, size: str = "224",
                   time_horizon: str = "1", action_dim: str = "7", constrained: str = "1",
                   name: str | None = None) -> QwenFastPolicy:
    """`qwen_fast:FOLDER[?fast=&unnorm_key=&device=&dtype=&size=&time_horizon=&action_dim=
    &constrained=&name=]`: see the module docstring."""
    return QwenFastPolicy.from_pretrained(
        path, fast=fast, unnorm_key=unnorm_key or None, device=device, dtype=dtype,
        size=_int(size, "size"), time_horizon=_int(time_horizon, "time_horizon"),
        action_dim=_int(action_dim, "action_dim"), constrained=_flag(constrained, "constrained"),
        name=name)


__all__ = ["QwenFastPolicy", "QwenGoal", "VisionPreprocess", "load_qwen_fast", "resize_frames",
           "ACTION_TOKEN_MIN", "ACTION_TOKEN_MAX"]
