"""The compact TAP policy, read top to bottom as the paper's method section.

phi (vision encoder) turns a frame into a spatial feature map (the Grad-CAM
layer) and then into visual tokens; psi (instruction encoder) turns an
instruction into word tokens; f_theta (a small transformer) reads
[observation tokens ; goal tokens ; readout] with segment embeddings, and the
action head maps the readout to a 7-D delta-EE action.

Stage 1 (inverse dynamics): goal = phi(o_{t+1}).   Stage 2 (behaviour
cloning): goal = psi(instruction), and psi also FiLM-modulates phi (a per-channel
scale and shift of its feature maps, identity at initialisation and in Stage 1),
so that "the carrot" and "the pumpkin" give different visual features. f_theta
and the head are shared.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum

import torch
from torch import nn

from tap_core.constants import IMAGE_SIZE
from tap_core.errors import ConfigError
from tap_core.jsontypes import is_int, is_number

ACTION_DIM = 7
ACTION_NAMES = ("dx", "dy", "dz", "rx", "ry", "rz", "gripper")  # a_t's dimensions, in order
PAD, UNK = "<pad>", "<unk>"


class Stage(str, Enum):
    """What a policy was trained for: Stage 1 predicts a_t from (o_t, o_{t+1}), Stage 2 and
    Standard BC predict a_t from (o_t, instruction)."""

    UNTRAINED = "untrained"
    INVERSE_DYNAMICS = "inverse_dynamics"  # Stage 1
    BEHAVIOR_CLONING = "behavior_cloning"  # Stage 2 and Standard BC

    def __str__(self) -> str:
        return self.value


SEGMENTS = ("observation", "goal_frame", "goal_instruction", "readout")


CONFIG_BOUNDS = {  # what a sidecar's architecture may ask for (each field, inclusive)
    "image_size": (16, 1024), "encoder_channels": (1, 4096), "feature_channels": (1, 4096),
    "token_grid": (1, 64), "d_model": (1, 4096), "n_layers": (1, 64), "n_heads": (1, 64),
    "mlp_ratio": (1, 16), "head_hidden": (1, 16384), "vocab_size": (3, 1_000_000),
    "max_words": (1, 512),
}
MAX_PARAMETERS = 500_000_000  # about 2 GB of float32 weights


@dataclass
class TapConfig:
    """Architecture of the compact TAP policy."""

    image_size: int = IMAGE_SIZE  # input frames are (3, image_size, image_size)
    encoder_channels: tuple[int, ...] = (32, 48)  # conv widths of phi: a 4x4 stride-4
    # patchify conv, then 3x3 stride-2 convs
    feature_channels: int = 48  # channels of phi's spatial feature map (the Grad-CAM layer)
    token_grid: int = 4  # the feature map is pooled to token_grid x token_grid visual tokens
    d_model: int = 64  # token width in f_theta
    n_layers: int = 2  # transformer layers of f_theta
    n_heads: int = 4  # attention heads
    mlp_ratio: int = 2  # transformer MLP width = mlp_ratio * d_model
    head_hidden: int = 128  # hidden width of the 2-layer action head
    vocab_size: int = 128  # max words in psi's vocabulary (incl. <pad>, <unk>)
    max_words: int = 16  # instructions are truncated / padded to this many words
    dropout: float = 0.0  # dropout in f_theta
    film: bool = True  # Stage 2: psi also FiLM-modulates phi's features (RT-1 style), so that
    # the instruction can pick which object the visual features follow

    def __post_init__(self) -> None:
        if not isinstance(self.encoder_channels, (list, tuple)) or not \
                1 <= len(self.encoder_channels) <= 6:
            raise ConfigError(f"TapConfig.encoder_channels must be 1 to 6 widths, got "
                              f"{self.encoder_channels!r:.80}")
        for name, (low, high) in CONFIG_BOUNDS.items():
            values = self.encoder_channels if name == "encoder_channels" else [getattr(self, name)]
            for v in values:
                if not is_int(v) or not low <= v <= high:
                    raise ConfigError(f"TapConfig.{name} must be a whole number in [{low}, "
                                      f"{high}], got {v!r:.40}")
        self.encoder_channels = tuple(int(c) for c in self.encoder_channels)
        if not is_number(self.dropout):
            raise ConfigError(f"TapConfig.dropout must be a number, got {self.dropout!r:.40}")
        if not isinstance(self.film, bool):
            raise ConfigError(f"TapConfig.film must be true or false, got {self.film!r:.40}")
        for name in CONFIG_BOUNDS:
            if name != "encoder_channels":
                setattr(self, name, int(getattr(self, name)))
        if not self.encoder_channels or min(self.encoder_channels) < 1:
            raise ConfigError(f"TapConfig.encoder_channels must be positive, got "
                              f"{self.encoder_channels}")
        if self.d_model % self.n_heads:
            raise ConfigError(f"TapConfig.d_model={self.d_model} must be divisible by "
                              f"n_heads={self.n_heads}")
        if self.vocab_size < 3:
            raise ConfigError(f"TapConfig.vocab_size must be >= 3, got {self.vocab_size}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"TapConfig.dropout must be in [0, 1), got {self.dropout}")
        stride = 2 ** (len(self.encoder_channels) + 1)
        if self.image_size % stride:
            raise ConfigError(f"TapConfig.image_size={self.image_size} must be a multiple of "
                              f"{stride} (the encoder's total stride)")
        grid = self.feature_grid
        if grid < self.token_grid or grid % self.token_grid:
            raise ConfigError(
                f"feature grid {grid}x{grid} (image_size {self.image_size} / "
                f"2^{len(self.encoder_channels) + 1}) must be a multiple of token_grid "
                f"{self.token_grid}"
            )
        if self.approx_parameters() > MAX_PARAMETERS:
            raise ConfigError(f"TapConfig implies about {self.approx_parameters():,} parameters; "
                              f"the workbench builds at most {MAX_PARAMETERS:,}")

    def approx_parameters(self) -> int:
        """The parameter count this config implies, roughly (weights of the large layers),
        computed before anything is allocated."""
        chans = [3, *self.encoder_channels, self.feature_channels]
        conv = sum(a * b * 9 for a, b in zip(chans, chans[1:], strict=False))
        d = self.d_model
        blocks = self.n_layers * (4 * d * d + 2 * self.mlp_ratio * d * d)
        return int(conv + blocks + self.vocab_size * d + self.feature_channels * d * 4
                   + d * self.head_hidden + self.head_hidden * 7)

    @property
    def feature_grid(self) -> int:
        """Side of phi's spatial feature map (16 at the default 128x128 input)."""
        return self.image_size // (2 ** (len(self.encoder_channels) + 1))

    @property
    def tokens_per_frame(self) -> int:
        return self.token_grid**2 + 1  # the pooled grid plus one keypoint token


# ----------------------------------------------------------------------------- phi
class VisionEncoder(nn.Module):
    """phi: frame (B, 3, H, W) in [0, 1] -> visual tokens (B, N, D).

    Where things are matters to a policy, so two coordinate channels are appended
    to the image and, beside the pooled grid tokens, a spatial-softmax keypoint
    token (the expected (x, y) of each feature channel, as in robomimic) carries
    precise positions. `feature_layer` is the last spatial conv: its output
    (B, C, h, w) is what Grad-CAM attributes to."""

    def __init__(self, cfg: TapConfig):
        super().__init__()
        layers, c_in = [], 3 + 2
        for i, c_out in enumerate(cfg.encoder_channels):
            conv = (PatchEmbed(c_out, cfg.image_size) if i == 0
                    else nn.Conv2d(c_in, c_out, 3, stride=2, padding=1))
            layers += [conv, nn.GroupNorm(4, c_out), MapGELU()]
            c_in = c_out
        self.stem = nn.Sequential(*layers)
        self.feature_layer = nn.Conv2d(c_in, cfg.feature_channels, 3, padding=1)
        self.feature_act = MapGELU()
        self.pool = nn.AdaptiveAvgPool2d(cfg.token_grid)
        self.proj = nn.Linear(cfg.feature_channels, cfg.d_model)
        self.keypoint_proj = nn.Linear(2 * cfg.feature_channels, cfg.d_model)
        self.temperature = nn.Parameter(torch.ones(1))
        self.register_buffer("grid_coords", coord_channels(cfg.feature_grid).flatten(2)[0].T,
                             persistent=False)  # (h*w, 2)
        # channels-last convolution weights: with PatchEmbed's channels-last output, every map
        # of phi stays (B, h, w, C) in memory, so oneDNN reorders none of them (the measured
        # step: docs/benchmarks.md, "Training speed"); checkpoints save weights contiguous
        self.to(memory_format=torch.channels_last)

    def feature_map(self, images: torch.Tensor, film: Film | None = None) -> torch.Tensor:
        x = self.stem(images)
        if film is not None:
            x = film.stem(x)
        x = self.feature_layer(x)
        if film is not None:
            x = film.feature(x)
        return self.feature_act(x)  # (B, C, h, w)

    def forward(self, images: torch.Tensor, film: Film | None = None) -> torch.Tensor:
        fmap = self.feature_map(images, film)  # (B, C, h, w), channels-last
        grid = self.pool(fmap).flatten(2).transpose(1, 2)  # (B, g*g, C)
        positions = fmap.permute(0, 2, 3, 1).flatten(1, 2)  # (B, h*w, C): a view, no copy
        attn = torch.softmax(positions / self.temperature, dim=1)  # over positions, per channel
        keypoints = (attn.transpose(1, 2) @ self.grid_coords).flatten(1)  # (B, 2C) expected
        # (x, y) per channel; its gradient reaches fmap channels-last, as the pool's does
        tokens = [self.proj(grid), self.keypoint_proj(keypoints)[:, None]]
        return torch.cat(tokens, dim=1)  # (B, g*g + 1, D)


class MapGELU(nn.GELU):
    """nn.GELU on a channels-last map, computed on its (B, h, w, C) view: that view is a
    contiguous tensor, which PyTorch hands to oneDNN's vectorised GELU (forward and backward);
    the channels-last layout itself takes ATen's slower generic kernel (measured:
    docs/benchmarks.md, "Channels-last phi"). The same function, the same layout out."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last):
            return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        return super().forward(x)


class PatchEmbed(nn.Conv2d):
    """phi's first layer: a 4x4 stride-4 convolution over [image * 2 - 1 ; x ; y], the image
    scaled to [-1, 1] plus two coordinate channels, taking the (B, 3, H, W) image alone.

    It has nn.Conv2d(5, C, 4, stride=4)'s parameters and initialisation, and computes the same
    map (to float rounding) faster: the patches do not overlap, so the convolution is one
    matmul over them, read from channels-last frames (what `frames_to_tensor` and the trainer
    give) with 12-float runs instead of 4; the coordinate channels are constant, so their share
    is a per-position bias, and the scaling to [-1, 1] folds into the weights (its speed:
    docs/benchmarks.md, "Training speed"). Its output is channels-last: the matmul gives each
    position's C channels in a row."""

    def __init__(self, out_channels: int, image_size: int, patch: int = 4):
        super().__init__(3 + 2, out_channels, patch, stride=patch)
        self.register_buffer("coords", coord_channels(image_size), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, _, h, w = images.shape
        p, c = self.stride[0], self.out_channels
        image_w = self.weight[:, :3]  # (C, 3, p, p); [:, 3:] weighs the coordinate channels
        const = (nn.functional.conv2d(self.coords, self.weight[:, 3:], self.bias, stride=p)
                 - image_w.sum(dim=(1, 2, 3))[None, :, None, None])  # (1, C, h/p, w/p)
        patches = (images.permute(0, 2, 3, 1).reshape(b, h // p, p, w // p, p, 3)
                   .permute(0, 1, 3, 2, 4, 5).reshape(b, (h // p) * (w // p), p * p * 3))
        kernel = (2.0 * image_w).permute(0, 2, 3, 1).reshape(c, p * p * 3)  # (C, p*p*3)
        out = torch.matmul(patches, kernel.T) + const.flatten(2).transpose(1, 2)  # (B, N, C)
        return out.view(b, h // p, w // p, c).permute(0, 3, 1, 2)


def coord_channels(size: int) -> torch.Tensor:
    ramp = torch.linspace(-1.0, 1.0, size)
    ys, xs = torch.meshgrid(ramp, ramp, indexing="ij")
    return torch.stack([xs, ys])[None]  # (1, 2, H, W)


# ----------------------------------------------------------------------------- psi
class Vocabulary:
    """Word-level vocabulary: <pad>=0, <unk>=1, then words in first-seen order."""

    def __init__(self, words: list[str] | None = None):
        self.words = [PAD, UNK] + [w for w in (words or []) if w not in (PAD, UNK)]
        self.index = {w: i for i, w in enumerate(self.words)}

    @staticmethod
    def split(text: str) -> list[str]:
        return re.findall(r"[a-z0-9]+", text.lower())

    @classmethod
    def build(cls, instructions: list[str], max_size: int) -> Vocabulary:
        seen: dict[str, None] = {}
        for text in instructions:
            for word in cls.split(text):
                seen.setdefault(word, None)
        vocab = cls(list(seen))
        if len(vocab) > max_size:
            raise ConfigError(
                f"instructions use {len(vocab)} distinct words (with <pad>, <unk>) but "
                f"TapConfig.vocab_size is {max_size}; raise vocab_size"
            )
        return vocab

    def encode(self, texts: list[str], max_words: int) -> torch.Tensor:
        """Word ids (B, max_words); unseen words map to <unk>, never an error."""
        ids = torch.zeros(len(texts), max_words, dtype=torch.long)
        for row, text in enumerate(texts):
            words = self.split(text)[:max_words]
            ids[row, : len(words)] = torch.tensor(
                [self.index.get(w, 1) for w in words], dtype=torch.long
            )
        return ids

    def __len__(self) -> int:
        return len(self.words)


@dataclass
class Film:
    """Per-sample, per-channel (1 + scale, shift) for phi's stem output and feature layer."""

    params: torch.Tensor  # (B, 2 * (C_stem + C_feature))
    stem_channels: int

    def _apply(self, x: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        scale, shift = params.chunk(2, dim=1)  # (B, C) each
        return x * (1.0 + scale[:, :, None, None]) + shift[:, :, None, None]

    def stem(self, x: torch.Tensor) -> torch.Tensor:
        return self._apply(x, self.params[:, : 2 * self.stem_channels])

    def feature(self, x: torch.Tensor) -> torch.Tensor:
        return self._apply(x, self.params[:, 2 * self.stem_channels:])


class InstructionEncoder(nn.Module):
    """psi: word ids (B, L) -> word tokens (B, L, D), a padding mask (B, L) and, with
    `cfg.film`, the FiLM parameters that condition phi (zero-initialised: identity)."""

    def __init__(self, cfg: TapConfig):
        super().__init__()
        self.embed = nn.Embedding(cfg.vocab_size, cfg.d_model, padding_idx=0)
        self.pos = nn.Parameter(torch.zeros(1, cfg.max_words, cfg.d_model))
        self.norm = nn.LayerNorm(cfg.d_model)
        nn.init.normal_(self.pos, std=0.02)
        self.stem_channels = cfg.encoder_channels[-1]
        self.film = None
        if cfg.film:
            self.film = nn.Linear(cfg.d_model, 2 * (self.stem_channels + cfg.feature_channels))
            nn.init.zeros_(self.film.weight)
            nn.init.zeros_(self.film.bias)

    def forward(self, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, Film | None]:
        tokens = self.norm(self.embed(ids) + self.pos[:, : ids.shape[1]])  # (B, L, D)
        padding = ids == 0
        if self.film is None:
            return tokens, padding, None
        keep = (~padding).unsqueeze(-1).to(tokens.dtype)  # (B, L, 1)
        pooled = (tokens * keep).sum(1) / keep.sum(1).clamp_min(1.0)  # (B, D)
        return tokens, padding, Film(self.film(pooled), self.stem_channels)


# ----------------------------------------------------------------------------- f_theta
class Backbone(nn.Module):
    """f_theta: a transformer over [observation ; goal ; readout] tokens -> readout (B, D)."""

    def __init__(self, cfg: TapConfig):
        super().__init__()
        self.spatial_pos = nn.Parameter(torch.zeros(1, cfg.tokens_per_frame, cfg.d_model))
        self.segment = nn.Embedding(len(SEGMENTS), cfg.d_model)
        self.readout = nn.Parameter(torch.zeros(1, 1, cfg.d_model))
        layer = nn.TransformerEncoderLayer(
            cfg.d_model, cfg.n_heads, cfg.mlp_ratio * cfg.d_model, cfg.dropout,
            activation="gelu", batch_first=True, norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.d_model)
        nn.init.normal_(self.spatial_pos, std=0.02)
        nn.init.normal_(self.readout, std=0.02)

    def _seg(self, name: str) -> torch.Tensor:
        return self.segment.weight[SEGMENTS.index(name)]  # (D,)

    def forward(
        self,
        obs_tokens: torch.Tensor,
        goal_tokens: torch.Tensor,
        goal_segment: str,
        goal_padding: torch.Tensor | None = None,
    ) -> torch.Tensor:
        b = obs_tokens.shape[0]
        obs = obs_tokens + self.spatial_pos + self._seg("observation")  # (B, N, D)
        goal = goal_tokens + self._seg(goal_segment)  # (B, M, D)
        if goal_segment == "goal_frame":
            goal = goal + self.spatial_pos
        readout = (self.readout + self._seg("readout")).expand(b, -1, -1)  # (B, 1, D)
        x = torch.cat([obs, goal, readout], dim=1)  # (B, N+M+1, D)
        mask = None
        if goal_padding is not None:
            keep = torch.zeros(b, obs.shape[1], dtype=torch.bool, device=x.device)
            mask = torch.cat([keep, goal_padding, keep[:, :1]], dim=1)  # (B, N+M+1)
        x = self.blocks(x, src_key_padding_mask=mask)
        return self.norm(x[:, -1])  # (B, D)


class ActionHead(nn.Module):
    """A 2-layer MLP from the readout to a normalised 7-D action in [-1, 1]."""

    def __init__(self, cfg: TapConfig):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(cfg.d_model, cfg.head_hidden), nn.GELU(),
            nn.Linear(cfg.head_hidden, ACTION_DIM),
        )

    def forward(self, readout: torch.Tensor) -> torch.Tensor:
        return self.net(readout)  # (B, 7)


# ----------------------------------------------------------------------------- policy
POLICY_MODULES = ("phi", "psi", "f_theta", "head")  # TapPolicy's modules, in build order


def initial_policy(cfg: TapConfig, seed: int) -> TapPolicy:
    """A fresh TapPolicy drawn as training with `seed` draws it (the weights Stage 1 and BC of
    that seed start from)."""
    torch.manual_seed(seed)
    return TapPolicy(cfg)


class TapPolicy(nn.Module):
    """The TAP policy: phi, psi, f_theta and the action head, plus action statistics.

    `forward` works in normalised action space (what the losses use);
    `predict` returns actions in the environment's units."""

    def __init__(self, cfg: TapConfig | None = None, vocab: Vocabulary | None = None):
        super().__init__()
        self.cfg = cfg or TapConfig()
        self.vocab = vocab or Vocabulary()
        self.stage = Stage.UNTRAINED
        self.phi = VisionEncoder(self.cfg)
        self.psi = InstructionEncoder(self.cfg)
        self.f_theta = Backbone(self.cfg)
        self.head = ActionHead(self.cfg)
        # 1st / 99th percentile action bounds of the training data (identity by default)
        self.register_buffer("action_low", -torch.ones(ACTION_DIM))
        self.register_buffer("action_high", torch.ones(ACTION_DIM))

    def set_vocabulary(self, vocab: Vocabulary) -> None:
        if len(vocab) > self.cfg.vocab_size:
            raise ConfigError(f"vocabulary of {len(vocab)} words exceeds vocab_size "
                              f"{self.cfg.vocab_size}")
        self.vocab = vocab

    def encode_instruction(self, instruction: list[str]) -> torch.Tensor:
        return self.vocab.encode(instruction, self.cfg.max_words).to(self.action_low.device)

    def forward(
        self,
        obs: torch.Tensor,
        next_obs: torch.Tensor | None = None,
        instruction_ids: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Normalised actions (B, 7) from o_t and exactly one goal."""
        if (next_obs is None) == (instruction_ids is None):
            raise ValueError("give exactly one of next_obs (Stage 1) or instruction (Stage 2)")
        if next_obs is not None:
            tokens = self.phi(torch.cat([obs, next_obs], dim=0))  # one call: (2B, N, D)
            obs_tokens, goal_tokens = tokens.chunk(2, dim=0)  # (B, N, D) each
            readout = self.f_theta(obs_tokens, goal_tokens, "goal_frame")
        else:
            word_tokens, padding, film = self.psi(instruction_ids)  # (B, L, D), (B, L)
            readout = self.f_theta(self.phi(obs, film), word_tokens, "goal_instruction", padding)
        return self.head(readout)  # (B, 7)

    def predict(
        self,
        obs: torch.Tensor,
        *,
        next_obs: torch.Tensor | None = None,
        instruction: list[str] | None = None,
    ) -> torch.Tensor:
        """De-normalised actions (B, 7); exactly one of next_obs or instruction."""
        _check_frames(obs, self.cfg, "obs")
        if next_obs is not None:
            _check_frames(next_obs, self.cfg, "next_obs")
            if next_obs.shape != obs.shape:
                raise ValueError(f"next_obs {tuple(next_obs.shape)} != obs {tuple(obs.shape)}")
        ids = None
        if instruction is not None:
            if isinstance(instruction, str) or len(instruction) != obs.shape[0]:
                raise ValueError("instruction must be a list of one string per observation")
            ids = self.encode_instruction(list(instruction))
        return self.denormalize(self.forward(obs, next_obs, ids))

    def normalize(self, actions: torch.Tensor) -> torch.Tensor:
        span = (self.action_high - self.action_low).clamp_min(1e-6)
        return (2.0 * (actions - self.action_low) / span - 1.0).clamp(-1.0, 1.0)

    def denormalize(self, actions: torch.Tensor, clamp: bool = True) -> torch.Tensor:
        """Normalised [-1, 1] actions in env units; clamp=False keeps gradients at the bounds
        (what an attribution of env-unit actions needs)."""
        span = self.action_high - self.action_low
        a = actions.clamp(-1.0, 1.0) if clamp else actions
        return (a + 1.0) / 2.0 * span + self.action_low


def _check_frames(x: torch.Tensor, cfg: TapConfig, name: str) -> None:
    expected = (3, cfg.image_size, cfg.image_size)
    if x.ndim != 4 or tuple(x.shape[1:]) != expected:
        raise ValueError(f"{name} must be [B, {', '.join(map(str, expected))}], "
                         f"got {list(x.shape)}")
    if not torch.is_floating_point(x):
        raise ValueError(f"{name} must be a float tensor in [0, 1], got {x.dtype}")


def action_bounds(actions: torch.Tensor, low_q: float = 0.01, high_q: float = 0.99):
    """1st / 99th percentile bounds per action dimension; degenerate dims get a unit span."""
    low = torch.quantile(actions.float(), low_q, dim=0)
    high = torch.quantile(actions.float(), high_q, dim=0)
    flat = (high - low) < 1e-6
    low = torch.where(flat, low - 1.0, low)
    high = torch.where(flat, high + 1.0, high)
    return low, high


def frames_to_tensor(frames) -> torch.Tensor:
    """uint8 frames (B, H, W, 3) (numpy or tensor) -> float (B, 3, H, W) in [0, 1]."""
    t = torch.as_tensor(frames)
    if t.ndim == 3:
        t = t[None]
    return t.permute(0, 3, 1, 2).float().div_(255.0)


def build_vocabulary(instructions: list[str], cfg: TapConfig) -> Vocabulary:
    return Vocabulary.build(instructions, cfg.vocab_size)


__all__ = [
    "ACTION_DIM", "TapConfig", "TapPolicy", "Vocabulary", "VisionEncoder", "PatchEmbed",
    "InstructionEncoder", "Backbone", "ActionHead", "action_bounds", "frames_to_tensor",
    "build_vocabulary",
]
