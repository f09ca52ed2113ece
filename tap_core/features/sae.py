"""A TopK sparse autoencoder (Gao et al., 2024), written once in plain PyTorch: a pre-bias,
an encoder, ReLU then the k largest kept (or, with `batch_topk`, the k * B largest over the
batch, Bussmann et al., 2024, with a threshold for inference), a decoder with unit-norm rows
and the AuxK loss that gives dead features a gradient. Inputs are scaled by one number, so
that their mean squared norm is the input width, and the scale is kept with the weights."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from tqdm import tqdm

from tap_core.errors import ConfigError

FORMAT = "tap-sae"


@dataclass
class SaeConfig:
    """An SAE's shape and training recipe."""

    d_in: int
    n_features: int
    k: int  # active features per row (L0)
    batch_topk: bool = False
    aux_k: int = 32  # dead features the AuxK loss reconstructs the residual with
    aux_coef: float = 1 / 32
    dead_after: int = 2000  # rows without a firing after which a feature counts as dead
    steps: int = 3000
    batch_size: int = 512
    lr: float = 2e-3
    seed: int = 0

    def __post_init__(self) -> None:
        if not 1 <= self.k <= self.n_features:
            raise ConfigError(f"an SAE's k must be in [1, {self.n_features}], got {self.k}")
        if self.d_in < 1 or self.steps < 1 or self.batch_size < 1:
            raise ConfigError("an SAE needs d_in, steps and batch_size of at least 1")


class TopKSAE(nn.Module):
    """x -> z = TopK(ReLU(W_enc (x / scale - b_dec) + b_enc)) -> x_hat = scale (z W_dec + b_dec)."""

    def __init__(self, cfg: SaeConfig):
        super().__init__()
        self.cfg = cfg
        self.w_enc = nn.Parameter(torch.empty(cfg.d_in, cfg.n_features))
        self.b_enc = nn.Parameter(torch.zeros(cfg.n_features))
        self.w_dec = nn.Parameter(torch.empty(cfg.n_features, cfg.d_in))
        self.b_dec = nn.Parameter(torch.zeros(cfg.d_in))
        self.register_buffer("scale", torch.ones(()))
        self.register_buffer("threshold", torch.zeros(()))  # BatchTopK's inference cut
        gen = torch.Generator().manual_seed(cfg.seed)
        w = torch.randn(cfg.n_features, cfg.d_in, generator=gen)
        self.w_dec.data = w / w.norm(dim=1, keepdim=True)
        self.w_enc.data = self.w_dec.data.T.clone()

    def pre(self, xs: torch.Tensor) -> torch.Tensor:
        """The ReLU'd encoder output before the TopK, of scaled inputs xs = x / scale."""
        return torch.relu((xs - self.b_dec) @ self.w_enc + self.b_enc)

    def encode(self, x: torch.Tensor, batch: bool = False) -> torch.Tensor:
        """Sparse codes (N, n_features): k per row, or (batch) k * N over the rows; BatchTopK
        at inference keeps what clears the learned threshold."""
        return self.sparsify(self.pre(x / self.scale), batch)

    def sparsify(self, acts: torch.Tensor, batch: bool = False) -> torch.Tensor:
        """The TopK (or BatchTopK) of encoder outputs."""
        if self.cfg.batch_topk and not batch:
            return acts * (acts > self.threshold)
        if batch:
            n = min(self.cfg.k * len(acts), acts.numel())
            flat = acts.flatten()
            keep = torch.zeros_like(flat).scatter_(0, flat.topk(n).indices, 1.0)
            return acts * keep.view_as(acts)
        top = acts.topk(self.cfg.k, dim=-1)
        return torch.zeros_like(acts).scatter_(-1, top.indices, top.values)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return (z @ self.w_dec + self.b_dec) * self.scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(x))

    def direction(self, feature: int) -> torch.Tensor:
        """A feature's decoder row in the layer's units (unit norm before the scale)."""
        return self.w_dec[feature].detach() * self.scale


def _normalise_decoder(sae: TopKSAE) -> None:
    """Unit-norm decoder rows, and the gradient's part along each row removed first."""
    w = sae.w_dec
    if w.grad is not None:
        w.grad -= (w.grad * w.data).sum(1, keepdim=True) * w.data
    w.data /= w.data.norm(dim=1, keepdim=True).clamp_min(1e-8)


def train_sae(x: np.ndarray, cfg: SaeConfig, progress: bool = True, desc: str = "sae"
              ) -> tuple[TopKSAE, list[float]]:
    """Fit an SAE on rows x (N, d_in) with Adam; returns it and the mean loss of each tenth of
    the steps (of each 100 past 1,000 steps)."""
    data = torch.as_tensor(np.asarray(x, np.float32))
    if data.ndim != 2 or data.shape[1] != cfg.d_in or len(data) < 2:
        raise ConfigError(f"an SAE of width {cfg.d_in} needs rows (N >= 2, {cfg.d_in}), got "
                          f"{tuple(data.shape)}")
    sae = TopKSAE(cfg)
    sae.scale.fill_(float(data.pow(2).sum(1).mean().sqrt()) / math.sqrt(cfg.d_in) or 1.0)
    sae.b_dec.data = data.mean(0) / sae.scale
    opt = torch.optim.Adam(sae.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    since = torch.zeros(cfg.n_features)  # rows since each feature last fired
    losses, run, cuts = [], 0.0, []
    every = max(1, min(100, cfg.steps // 10))  # steps per logged loss
    for step in tqdm(range(cfg.steps), desc=desc, disable=not progress):
        xb = data[torch.randint(len(data), (cfg.batch_size,), generator=gen)] / sae.scale
        acts = sae.pre(xb)
        z = sae.sparsify(acts, batch=cfg.batch_topk)
        recon = z @ sae.w_dec + sae.b_dec
        err = xb - recon
        loss = err.pow(2).sum(1).mean() / xb.var(0).sum().clamp_min(1e-8)
        fired = (z > 0).any(0)
        since = torch.where(fired, torch.zeros_like(since), since + len(xb))
        dead = since > cfg.dead_after
        if dead.any() and cfg.aux_coef > 0:
            dead_acts = acts * dead
            k = min(cfg.aux_k, int(dead.sum()))
            top = dead_acts.topk(k, dim=-1)
            aux = torch.zeros_like(acts).scatter_(-1, top.indices, top.values) @ sae.w_dec
            loss = loss + cfg.aux_coef * (err.detach() - aux).pow(2).sum(1).mean() / \
                err.detach().pow(2).sum(1).mean().clamp_min(1e-8)
        if cfg.batch_topk:
            nz = z[z > 0]
            if len(nz):
                cuts.append(float(nz.min().detach()))
        opt.zero_grad()
        loss.backward()
        _normalise_decoder(sae)
        opt.step()
        _normalise_decoder(sae)
        run += float(loss.detach())
        if (step + 1) % every == 0:
            losses.append(run / every)
            run = 0.0
    if cuts:
        sae.threshold.fill_(float(np.mean(cuts[len(cuts) // 2:])))
    return sae.eval(), losses


def _weights(path: Path) -> Path:
    """A dictionary's weights file beside its sidecar (not a policy checkpoint)."""
    return path.parent / f"{path.stem}.safetensors"


def save_sae(sae: TopKSAE, path: str | Path, meta: dict | None = None) -> Path:
    """`<path>.safetensors` (float16 weights) and `<path>.json` (config and `meta`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to(torch.float16).contiguous() for k, v in sae.state_dict().items()}
    save_file(tensors, str(_weights(path)))
    side = {"format": FORMAT, "config": asdict(sae.cfg), "meta": meta or {}}
    path.with_suffix(".json").write_text(json.dumps(side, indent=1))
    return _weights(path)


def load_sae(path: str | Path) -> tuple[TopKSAE, dict]:
    """An SAE saved by `save_sae` and its meta; a file of another kind is refused."""
    path = Path(path)
    try:
        side = json.loads(path.with_suffix(".json").read_text())
        if side.get("format") != FORMAT:
            raise ConfigError(f"{path}: not a {FORMAT} file")
        sae = TopKSAE(SaeConfig(**side["config"]))
        state = load_file(str(_weights(path)))
        sae.load_state_dict({k: v.float() for k, v in state.items()})
    except (OSError, ValueError, TypeError, KeyError, RuntimeError) as err:
        raise ConfigError(f"{path}: cannot read this dictionary ({err})") from err
    return sae.eval(), side.get("meta") or {}
