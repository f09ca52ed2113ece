"""FAST action tokens (Pertsch et al., 2025) without remote code: scipy's DCT and `tokenizers`.

FAST turns an action chunk (time_horizon, action_dim) in [-1, 1] into a short token string:
DCT-II along time (norm "ortho"), scale and round, shift by `min_token` so every coefficient is
a non-negative integer, write each as one character (`chr`), then byte-level BPE. Decoding runs
that backwards: BPE ids -> text -> `ord(c) + min_token` -> reshape (time_horizon, action_dim)
-> divide by scale -> inverse DCT.

A FAST folder has the layout of the hub's `physical-intelligence/fast` processor (the same files
its `UniversalActionProcessor.save_pretrained` writes); only two are read:

    processor_config.json   {"scale": 10, "vocab_size": 2048, "min_token": -354,
                             "action_dim": ..., "time_horizon": ..., "processor_class":
                             "UniversalActionProcessor", "auto_map": {...}}
    tokenizer.json          the byte-level BPE tokenizer (tokenizers' JSON format)

`time_horizon` and `action_dim` may be null there (FAST then takes them from the last encode);
NORA and TAP override them to 1 and 7, so `FastTokenizer.load` takes both as arguments.
`FastTokenizer.fit` is FAST's own `fit`: a `ByteLevelBPETokenizer` trained over the rounded DCT
characters with the whole coefficient range as its initial alphabet.

Deviations from the reference code, on purpose: on a string of the wrong length FAST prints
the error and returns zeros; `decode(..., strict=True)` raises `ActionDecodeError` instead, and
`strict=False` returns zeros and says so in `DecodeResult.ok`. FAST's encoder silently drops a
coefficient whose character the BPE never saw in training (no unknown token); `encode` raises
`ActionDecodeError` instead.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.fft import dct, idct
from tokenizers import ByteLevelBPETokenizer, Tokenizer
from tokenizers.trainers import BpeTrainer

from tap_core.errors import ConfigError, TapError

PROCESSOR_CONFIG = "processor_config.json"
TOKENIZER_FILE = "tokenizer.json"


class ActionDecodeError(TapError, ValueError):
    """FAST tokens that do not decode to a (time_horizon, action_dim) chunk."""


@dataclass
class DecodeResult:
    """One decoded chunk: the actions, and whether the token string had the right length."""

    actions: np.ndarray  # (time_horizon, action_dim) float64, zeros when not ok
    ok: bool
    n_coefficients: int  # how many coefficients the tokens spelled


class FastTokenizer:
    """FAST's decoder and encoder over a `tokenizers.Tokenizer` (no transformers, no remote code)."""

    def __init__(self, bpe, *, scale: float, min_token: int, time_horizon: int,
                 action_dim: int, vocab_size: int | None = None):
        if time_horizon is None or action_dim is None or int(time_horizon) < 1 \
                or int(action_dim) < 1:
            raise ConfigError(f"FAST needs time_horizon >= 1 and action_dim >= 1, got "
                              f"{time_horizon} and {action_dim} (NORA / TAP use 1 and 7)")
        if not float(scale) > 0:
            raise ConfigError(f"FAST scale must be > 0, got {scale}")
        self.bpe = bpe
        self.scale = float(scale)
        self.min_token = int(min_token)
        self.time_horizon = int(time_horizon)
        self.action_dim = int(action_dim)
        self.vocab_size = int(vocab_size or bpe.get_vocab_size())

    # ------------------------------------------------------------------ files
    @classmethod
    def load(cls, folder: str | os.PathLike, *, time_horizon: int | None = None,
             action_dim: int | None = None) -> FastTokenizer:
        """Read a FAST folder; `time_horizon` / `action_dim` override the folder's values."""

        folder = Path(folder)
        cfg_path, tok_path = folder / PROCESSOR_CONFIG, folder / TOKENIZER_FILE
        for p in (cfg_path, tok_path):
            if not p.is_file():
                raise ConfigError(f"{folder} is not a FAST tokenizer folder: {p.name} is missing "
                                  f"(expected {PROCESSOR_CONFIG} and {TOKENIZER_FILE}, the layout "
                                  "of physical-intelligence/fast)")
        try:
            cfg = json.loads(cfg_path.read_text())
        except json.JSONDecodeError as err:
            raise ConfigError(f"{cfg_path} is not valid JSON: {err}") from err
        missing = [k for k in ("scale", "min_token") if k not in cfg]
        if missing:
            raise ConfigError(f"{cfg_path} lacks {', '.join(missing)}: not a FAST processor config")
        try:
            bpe = Tokenizer.from_file(str(tok_path))
        except Exception as err:  # tokenizers raises a bare Exception on bad JSON
            raise ConfigError(f"{tok_path} is not a tokenizers JSON file: {err}") from err
        return cls(bpe, scale=cfg["scale"], min_token=cfg["min_token"],
                   time_horizon=time_horizon or cfg.get("time_horizon"),
                   action_dim=action_dim or cfg.get("action_dim"),
                   vocab_size=cfg.get("vocab_size"))

    def save(self, folder: str | os.PathLike) -> Path:
        """Write processor_config.json and tokenizer.json (FAST's layout)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.bpe.save(str(folder / TOKENIZER_FILE))
        cfg = {
            "processor_class": "UniversalActionProcessor",
            "auto_map": {"AutoProcessor": "processing_action_tokenizer.UniversalActionProcessor"},
            "scale": self.scale, "vocab_size": self.vocab_size, "min_token": self.min_token,
            "time_horizon": self.time_horizon, "action_dim": self.action_dim,
        }
        (folder / PROCESSOR_CONFIG).write_text(json.dumps(cfg, indent=2))
        return folder

    # ------------------------------------------------------------------ fit / encode
    @classmethod
    def fit(cls, chunks: Iterable[np.ndarray], *, scale: float = 10.0, vocab_size: int = 1024,
            time_horizon: int | None = None, action_dim: int | None = None,
            min_frequency: int = 2) -> FastTokenizer:
        """Train the BPE over rounded DCT coefficients of normalised chunks (T, D), like FAST."""

        chunks = [np.asarray(c, dtype=np.float64) for c in chunks]
        if not chunks or any(c.ndim != 2 for c in chunks):
            raise ConfigError("fit needs a non-empty list of (time_horizon, action_dim) chunks")
        coeffs = [np.around(dct(c, axis=0, norm="ortho").ravel() * scale).astype(int)
                  for c in chunks]
        flat = np.concatenate(coeffs)
        lo, hi = int(flat.min()), int(flat.max())
        if hi - lo > vocab_size:
            raise ConfigError(f"vocab_size {vocab_size} is smaller than the coefficient range "
                              f"{hi - lo} (lower scale or raise vocab_size)")
        bpe = ByteLevelBPETokenizer()
        trainer = BpeTrainer(vocab_size=vocab_size, min_frequency=min_frequency,
                             show_progress=False, special_tokens=[],
                             initial_alphabet=[chr(i) for i in range(hi - lo + 1)],
                             max_token_length=10000)
        bpe._tokenizer.train_from_iterator(
            ("".join(map(chr, c - lo)) for c in coeffs), trainer=trainer)
        shape = chunks[0].shape
        return cls(bpe._tokenizer, scale=scale, min_token=lo,
                   time_horizon=time_horizon or shape[0], action_dim=action_dim or shape[1],
                   vocab_size=vocab_size)

    def encode(self, chunk: np.ndarray) -> list[int]:
        """FAST token ids (0-based, before any VLM offset) of one chunk (T, D) in [-1, 1]."""
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.shape != (self.time_horizon, self.action_dim):
            chunk = chunk.reshape(self.time_horizon, self.action_dim)
        coeff = np.around(dct(chunk, axis=0, norm="ortho") * self.scale).ravel()
        text = "".join(map(chr, np.maximum(coeff - self.min_token, 0).astype(int)))
        ids = list(self.bpe.encode(text).ids)
        if self.bpe.decode(ids, skip_special_tokens=False) != text:
            # FAST itself would return the shorter string: the BPE drops characters it never
            # saw in training (coefficients outside the fitted range)
            raise ActionDecodeError(f"chunk has DCT coefficients outside the tokenizer's range "
                                    f"(rounded, shifted: {sorted(set(map(ord, text)))}); they "
                                    "would be dropped")
        return ids

    # ------------------------------------------------------------------ decode
    def n_coefficients(self, ids: Sequence[int]) -> int | None:
        """How many DCT coefficients the ids spell; None while a multi-byte character is cut."""
        text = self.bpe.decode(list(map(int, ids)), skip_special_tokens=False)
        return None if "\ufffd" in text else len(text)

    def decode_one(self, ids: Sequence[int], *, strict: bool = False) -> DecodeResult:
        """One chunk (time_horizon, action_dim) in roughly [-1, 1] from 0-based FAST ids."""
        text = self.bpe.decode(list(map(int, ids)), skip_special_tokens=False)
        n = self.time_horizon * self.action_dim
        if len(text) != n or "\ufffd" in text:
            if strict:
                raise ActionDecodeError(
                    f"FAST tokens {list(ids)[:12]} spell {len(text)} coefficients, expected "
                    f"time_horizon x action_dim = {self.time_horizon} x {self.action_dim} = {n}")
            return DecodeResult(np.zeros((self.time_horizon, self.action_dim)), False, len(text))
        coeff = (np.fromiter(map(ord, text), dtype=np.int64, count=n) + self.min_token)
        coeff = coeff.reshape(self.time_horizon, self.action_dim).astype(np.float64)
        return DecodeResult(idct(coeff / self.scale, axis=0, norm="ortho"), True, n)

    def decode(self, token_ids, *, strict: bool = True) -> np.ndarray:
        """Actions from FAST ids: one sequence -> (T, D); a list of sequences -> (B, T, D)."""
        seqs = list(token_ids)
        batched = bool(seqs) and not np.isscalar(seqs[0]) and hasattr(seqs[0], "__len__")
        if not batched:
            return self.decode_one(seqs, strict=strict).actions
        return np.stack([self.decode_one(s, strict=strict).actions for s in seqs])

    def token_strings(self) -> list[str]:
        """The decoded text of every FAST id 0..vocab_size-1 ('' past the BPE's vocabulary)."""
        size = self.bpe.get_vocab_size()
        return [self.bpe.decode([i], skip_special_tokens=False) if i < size else ""
                for i in range(self.vocab_size)]


# ----------------------------------------------------------------------------- norm stats
def load_norm_stats(path: str | os.PathLike, key: str | None = "bridge_orig"
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(q01, q99) action bounds from an OpenVLA / NORA norm_stats.json: stats[key]["action"].

    With key None the file must hold exactly one dataset."""
    path = Path(path)
    try:
        stats = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"cannot read norm stats {path}: {err}") from err
    if not isinstance(stats, dict) or not stats:
        raise ConfigError(f"{path} holds no dataset statistics")
    if key is None:
        if len(stats) != 1:
            raise ConfigError(f"{path} holds several datasets ({', '.join(stats)}); name one as "
                              "the unnorm key")
        key = next(iter(stats))
    if key not in stats:
        raise ConfigError(f"unnorm key {key!r} is not in {path}; allowed: {', '.join(stats)}")
    action = stats[key].get("action", stats[key])
    try:
        q01, q99 = np.asarray(action["q01"], float), np.asarray(action["q99"], float)
    except KeyError as err:
        raise ConfigError(f"{path}[{key!r}] has no action q01 / q99") from err
    if q01.shape != q99.shape or q01.ndim != 1:
        raise ConfigError(f"{path}[{key!r}]: q01 {q01.shape} and q99 {q99.shape} differ")
    return q01, q99


def unnormalize(actions, q01, q99):
    """NORA's de-normalisation, every dimension (its `mask` is read but not applied there):
    0.5 (a + 1) (q99 - q01) + q01. For Bridge / WidowX q01 = 0, q99 = 1 on the gripper, so the
    last dimension lands in [0, 1] with 1 = open, the workbench's convention too. Works on numpy
    arrays and (differentiably) on torch tensors."""
    return 0.5 * (actions + 1.0) * (q99 - q01) + q01


__all__ = ["FastTokenizer", "DecodeResult", "ActionDecodeError", "load_norm_stats", "unnormalize"]
