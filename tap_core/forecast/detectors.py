"""Failure detectors over per-step features, one interface: `fit(train_episodes)` and
`score(episode) -> (T,)` step scores, higher meaning "failing". Each saves to and loads from
plain arrays (`state()`, `from_state`), never a pickle.

- `MLPProbe`: SAFE's learned probe, a 2-layer MLP on each step's features trained with the
  episode's outcome as every step's label (class-balanced), its score the running mean of the
  step probabilities so far (our choice of accumulation: one odd frame does not alarm).
- `LSTMProbe`: SAFE's sequence probe, an LSTM over the steps so far (scored in numpy).
- `Mahalanobis` and `KNN`: success-only out-of-distribution scores in feature space (the
  FAIL-Detect family): distance from the training successes' steps.
- `SAEReconstruction`: success-only too: a step's reconstruction error under a TopK sparse
  dictionary of the training successes' steps (tap_core.features.sae; the
  physical-AI-interpretability score, issue 44).
- `ActionConsistency` (`stac`): STAC-like, the spread of the policy's actions under small
  observation noise (features.action_spread, K noisy copies of each frame; a chunked policy's
  whole chunk), each dimension in units of the training episodes' action spread; needs no
  outcome label, only the features' CONSISTENCY part.
- `ElapsedTime`: the step's time alone, the floor any detector must beat.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from tap_core.constants import CONTROL_HZ
from tap_core.errors import AnalysisError

if TYPE_CHECKING:
    from tap_core.forecast.features import EpisodeFeatures


class Detector(Protocol):
    """What every detector offers."""

    name: str

    def fit(self, train: Sequence[EpisodeFeatures]) -> Detector: ...

    def score(self, episode: EpisodeFeatures) -> np.ndarray: ...

    def state(self) -> dict[str, np.ndarray]: ...


def _split(train: Sequence[EpisodeFeatures]) -> tuple[list, list]:
    ok = [e for e in train if e.success]
    bad = [e for e in train if not e.success]
    return ok, bad


def _both_outcomes(train: Sequence[EpisodeFeatures], probe: str) -> tuple[list, list]:
    """(successes, failures); AnalysisError unless there are both to learn from."""
    ok, bad = _split(train)
    if not ok or not bad:
        raise AnalysisError(f"the {probe} probe needs successes and failures to train on, got "
                            f"{len(ok)} and {len(bad)}")
    return ok, bad


class _Standardise:
    """Feature mean and spread of the training steps."""

    def __init__(self, x: np.ndarray | None = None, mean=None, std=None) -> None:
        if x is not None:
            mean, std = x.mean(0), x.std(0)
        self.mean = np.asarray(mean, np.float32)
        self.std = np.maximum(np.asarray(std, np.float32), 1e-6)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, np.float32) - self.mean) / self.std


# ----------------------------------------------------------------------------- the floor
class ElapsedTime:
    """Seconds since the start: every episode's score rises alike."""

    name = "elapsed_time"

    def fit(self, train: Sequence[EpisodeFeatures]) -> ElapsedTime:
        return self

    def score(self, episode: EpisodeFeatures) -> np.ndarray:
        return (np.arange(episode.num_steps) + 1) / CONTROL_HZ

    def state(self) -> dict[str, np.ndarray]:
        return {}


# ----------------------------------------------------------------------------- label-free
def _spread(episode: EpisodeFeatures) -> np.ndarray:
    from tap_core.forecast.features import CONSISTENCY

    if CONSISTENCY not in episode.parts:
        raise AnalysisError(f"episode {episode.episode_id} has no action spread under noise "
                            "(the stac detector needs features computed with a "
                            "ConsistencyConfig; a black box's are not)")
    return np.asarray(episode.parts[CONSISTENCY], np.float64)


class ActionConsistency:
    """STAC-like statistical action consistency: at step t, the spread of the policy's
    actions over K noisy copies of frame t (per dimension, features.action_spread), each
    dimension divided by the standard deviation of the training episodes' own actions in it
    (so a translation and the gripper count alike; no outcome label is read, so it learns
    from successes and failures alike, or from none: scale 1), averaged over the dimensions;
    the step score is the running mean over the steps so far (as the MLP probe's: one
    unstable frame, a grasp decision, does not alarm alone)."""

    name = "stac"

    def __init__(self, scale: np.ndarray | None = None) -> None:
        self.scale = None if scale is None else np.asarray(scale, np.float64)

    def fit(self, train: Sequence[EpisodeFeatures]) -> ActionConsistency:
        if train:
            a = np.concatenate([e.parts["action"] for e in train]).astype(np.float64)
            std = a.std(0)
            self.scale = np.maximum(std, max(float(np.median(std)), 1e-9) * 1e-3)
        return self

    def step_spread(self, episode: EpisodeFeatures) -> np.ndarray:
        """The scaled spread of each step alone (T,)."""
        s = _spread(episode)
        scale = np.ones(s.shape[1]) if self.scale is None else self.scale
        return (s / scale).mean(1)

    def score(self, episode: EpisodeFeatures) -> np.ndarray:
        p = self.step_spread(episode)
        return np.cumsum(p) / np.arange(1, len(p) + 1)

    def state(self) -> dict[str, np.ndarray]:
        return {} if self.scale is None else {"scale": self.scale}

    @classmethod
    def from_state(cls, s: dict[str, np.ndarray]) -> ActionConsistency:
        return cls(s.get("scale"))


# ----------------------------------------------------------------------------- success-only
class Mahalanobis:
    """Mahalanobis distance of a step from the training successes' steps (a shrunk
    covariance: more feature dimensions than a few successes pin down)."""

    name = "mahalanobis"

    def __init__(self, shrinkage: float = 0.1) -> None:
        self.shrinkage = shrinkage

    def fit(self, train: Sequence[EpisodeFeatures]) -> Mahalanobis:
        ok, _ = _split(train)
        if not ok:
            raise AnalysisError("Mahalanobis needs successful training rollouts")
        x = np.concatenate([e.x for e in ok])
        self.norm = _Standardise(x)
        z = self.norm(x)
        self.centre = z.mean(0)
        cov = np.cov(z, rowvar=False)
        d = cov.shape[0]
        cov = (1 - self.shrinkage) * cov + self.shrinkage * np.trace(cov) / d * np.eye(d)
        self.precision = np.linalg.inv(cov).astype(np.float32)
        return self

    def score(self, episode: EpisodeFeatures) -> np.ndarray:
        z = self.norm(episode.x) - self.centre
        return np.sqrt(np.maximum(np.einsum("ti,ij,tj->t", z, self.precision, z), 0.0))

    def state(self) -> dict[str, np.ndarray]:
        return {"mean": self.norm.mean, "std": self.norm.std, "centre": self.centre,
                "precision": self.precision}

    @classmethod
    def from_state(cls, s: dict[str, np.ndarray]) -> Mahalanobis:
        det = cls()
        det.norm, det.centre, det.precision = _Standardise(None, s["mean"], s["std"]), \
            s["centre"], s["precision"]
        return det


class SAEReconstruction:
    """Mean squared reconstruction error of a step's standardised features under a TopK
    dictionary learned on the training successes' steps: what the successes' features cannot
    rebuild is unlike them."""

    name = "sae"

    def __init__(self, expansion: int = 2, k: int = 16, steps: int = 800, seed: int = 0) -> None:
        self.expansion, self.k, self.steps, self.seed = expansion, k, steps, seed

    def fit(self, train: Sequence[EpisodeFeatures]) -> SAEReconstruction:
        from tap_core.features.sae import SaeConfig, train_sae  # heavy: torch

        ok, _ = _split(train)
        if not ok:
            raise AnalysisError("the SAE score needs successful training rollouts")
        x = np.concatenate([e.x for e in ok])
        self.norm = _Standardise(x)
        d = x.shape[1]
        k = min(self.k, max(1, d // 8))  # sparse against the width: a k near it rebuilds all
        cfg = SaeConfig(d, self.expansion * d, k, steps=self.steps, seed=self.seed)
        self.sae, _ = train_sae(self.norm(x), cfg, progress=False)
        return self

    def score(self, episode: EpisodeFeatures) -> np.ndarray:
        import torch  # heavy

        z = torch.as_tensor(self.norm(episode.x))
        with torch.no_grad():
            return (z - self.sae(z)).pow(2).mean(1).numpy().astype(np.float64)

    def state(self) -> dict[str, np.ndarray]:
        cfg = self.sae.cfg
        return {"mean": self.norm.mean, "std": self.norm.std,
                "shape": np.array([cfg.d_in, cfg.n_features, cfg.k]),
                **{f"sae.{k}": v.numpy() for k, v in self.sae.state_dict().items()}}

    @classmethod
    def from_state(cls, s: dict[str, np.ndarray]) -> SAEReconstruction:
        import torch  # heavy

        from tap_core.features.sae import SaeConfig, TopKSAE  # heavy: torch

        d_in, n, k = (int(v) for v in s["shape"])
        det = cls(k=k)
        det.norm = _Standardise(None, s["mean"], s["std"])
        det.sae = TopKSAE(SaeConfig(d_in, n, k)).eval()
        det.sae.load_state_dict({key[4:]: torch.as_tensor(v) for key, v in s.items()
                                 if key.startswith("sae.")})
        return det


class KNN:
    """Distance to the k-th nearest training-success step (standardised features; at most
    `bank` steps kept, drawn with `seed`)."""

    name = "knn"

    def __init__(self, k: int = 5, bank: int = 4000, seed: int = 0) -> None:
        self.k, self.bank, self.seed = k, bank, seed

    def fit(self, train: Sequence[EpisodeFeatures]) -> KNN:
        ok, _ = _split(train)
        if not ok:
            raise AnalysisError("kNN needs successful training rollouts")
        x = np.concatenate([e.x for e in ok])
        self.norm = _Standardise(x)
        z = self.norm(x)
        if len(z) > self.bank:
            z = z[np.random.default_rng(self.seed).choice(len(z), self.bank, replace=False)]
        self.points = z
        return self

    def score(self, episode: EpisodeFeatures) -> np.ndarray:
        z = self.norm(episode.x)
        d2 = ((z * z).sum(1)[:, None] - 2 * z @ self.points.T
              + (self.points * self.points).sum(1)[None])  # (T, N)
        k = min(self.k, self.points.shape[0]) - 1
        return np.sqrt(np.maximum(np.partition(d2, k, axis=1)[:, k], 0.0))

    def state(self) -> dict[str, np.ndarray]:
        return {"mean": self.norm.mean, "std": self.norm.std, "points": self.points,
                "k": np.array(self.k)}

    @classmethod
    def from_state(cls, s: dict[str, np.ndarray]) -> KNN:
        det = cls(int(s["k"]))
        det.norm, det.points = _Standardise(None, s["mean"], s["std"]), s["points"]
        return det


# ----------------------------------------------------------------------------- learned
class MLPProbe:
    """SAFE's MLP: p_t = sigmoid(MLP(x_t)), trained on success and failure rollouts with the
    outcome as each step's label (each class weighted to half the loss); the step score is
    the running mean of p over the steps so far. Trained with torch, scored in numpy."""

    name = "mlp"

    def __init__(self, hidden: int = 64, epochs: int = 200, lr: float = 1e-3,
                 weight_decay: float = 1e-2, seed: int = 0) -> None:
        self.hidden, self.epochs, self.lr = hidden, epochs, lr
        self.weight_decay, self.seed = weight_decay, seed

    def fit(self, train: Sequence[EpisodeFeatures]) -> MLPProbe:
        import torch  # heavy: torch

        _both_outcomes(train, "MLP")
        x = np.concatenate([e.x for e in train])
        y = np.concatenate([np.full(e.num_steps, 0.0 if e.success else 1.0) for e in train])
        self.norm = _Standardise(x)
        torch.manual_seed(self.seed)
        net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], self.hidden), torch.nn.ReLU(),
                                  torch.nn.Linear(self.hidden, 1))
        xt, yt = torch.from_numpy(self.norm(x)), torch.from_numpy(y.astype(np.float32))
        pos = float(yt.mean())
        weight = torch.where(yt > 0, 0.5 / pos, 0.5 / (1 - pos))
        opt = torch.optim.AdamW(net.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        for _ in range(self.epochs):  # full batch: a few thousand steps
            opt.zero_grad()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(
                net(xt)[:, 0], yt, weight=weight)
            loss.backward()
            opt.step()
        self.w1, self.b1 = (net[0].weight.detach().numpy().T.copy(),
                            net[0].bias.detach().numpy().copy())
        self.w2, self.b2 = (net[2].weight.detach().numpy().T.copy(),
                            net[2].bias.detach().numpy().copy())
        return self

    def step_probability(self, x: np.ndarray) -> np.ndarray:
        """p_t of each step alone (T,)."""
        h = np.maximum(self.norm(x) @ self.w1 + self.b1, 0.0)  # (T, H)
        return _sigmoid((h @ self.w2 + self.b2)[:, 0])

    def score(self, episode: EpisodeFeatures) -> np.ndarray:
        p = self.step_probability(episode.x)
        return np.cumsum(p) / np.arange(1, len(p) + 1)

    def state(self) -> dict[str, np.ndarray]:
        return {"mean": self.norm.mean, "std": self.norm.std, "w1": self.w1, "b1": self.b1,
                "w2": self.w2, "b2": self.b2}

    @classmethod
    def from_state(cls, s: dict[str, np.ndarray]) -> MLPProbe:
        det = cls(hidden=int(s["w1"].shape[1]))
        det.norm = _Standardise(None, s["mean"], s["std"])
        det.w1, det.b1, det.w2, det.b2 = s["w1"], s["b1"], s["w2"], s["b2"]
        return det


class LSTMProbe:
    """SAFE's sequence probe: an LSTM over the steps so far, p_t = sigmoid(w . h_t + b),
    trained like the MLP (every step labelled with the outcome, classes weighted to half the
    loss each), stopped early on a fifth of each class held out (a recurrent net memorises a
    few hundred sequences fast). Trained with torch, scored in numpy (one recurrence per
    step)."""

    name = "lstm"

    def __init__(self, hidden: int = 32, epochs: int = 200, lr: float = 3e-3,
                 weight_decay: float = 1e-2, seed: int = 0) -> None:
        self.hidden, self.epochs, self.lr = hidden, epochs, lr
        self.weight_decay, self.seed = weight_decay, seed

    def fit(self, train: Sequence[EpisodeFeatures]) -> LSTMProbe:
        import torch  # heavy: torch

        ok, bad = _both_outcomes(train, "LSTM")
        self.norm = _Standardise(np.concatenate([e.x for e in train]))
        rng = np.random.default_rng(self.seed)
        val = {i for group in (ok, bad) for i in
               rng.permutation([train.index(e) for e in group])[: max(1, len(group) // 5)]}
        fit = self._batch([e for i, e in enumerate(train) if i not in val])
        held = self._batch([e for i, e in enumerate(train) if i in val])
        torch.manual_seed(self.seed)
        lstm = torch.nn.LSTM(fit[0].shape[2], self.hidden, batch_first=True)
        head = torch.nn.Linear(self.hidden, 1)
        params = [*lstm.parameters(), *head.parameters()]
        opt = torch.optim.AdamW(params, lr=self.lr, weight_decay=self.weight_decay)

        def loss(x, y, w):
            logits = head(lstm(x)[0])[..., 0]  # (N, T)
            return (torch.nn.functional.binary_cross_entropy_with_logits(
                logits, y, reduction="none") * w).sum() / w.sum()

        best = (float("inf"), None)
        for epoch in range(self.epochs):  # full batch: a few hundred episodes
            opt.zero_grad()
            loss(*fit).backward()
            opt.step()
            if epoch % 5 == 4:  # early stopping on the held-out fifth of each class
                with torch.no_grad():
                    value = float(loss(*held))
                if value < best[0]:
                    best = (value, {k: v.detach().numpy().copy()
                                    for k, v in [*lstm.state_dict().items(),
                                                 ("head_w", head.weight[0]),
                                                 ("head_b", head.bias)]})
        self.weights = best[1]
        return self

    def _batch(self, episodes: Sequence[EpisodeFeatures]):
        """Padded features (N, T, F), labels (N, T) and class-balanced step weights (N, T)."""
        import torch  # heavy: torch

        longest = max(e.num_steps for e in episodes)
        x = np.zeros((len(episodes), longest, self.norm.mean.shape[0]), np.float32)
        mask = np.zeros((len(episodes), longest), np.float32)
        for i, e in enumerate(episodes):
            x[i, : e.num_steps], mask[i, : e.num_steps] = self.norm(e.x), 1.0
        y = np.array([0.0 if e.success else 1.0 for e in episodes], np.float32)
        share = float((mask * y[:, None]).sum() / mask.sum())
        weight = mask * np.where(y > 0, 0.5 / share, 0.5 / (1 - share))[:, None]
        return (torch.from_numpy(x), torch.from_numpy(np.repeat(y[:, None], longest, 1)),
                torch.from_numpy(weight.astype(np.float32)))

    def score(self, episode: EpisodeFeatures) -> np.ndarray:
        w = self.weights
        x = self.norm(episode.x) @ w["weight_ih_l0"].T + w["bias_ih_l0"] + w["bias_hh_l0"]
        h = c = np.zeros(self.weights["weight_hh_l0"].shape[1], np.float32)
        out = np.empty(len(x))
        for t in range(len(x)):  # torch's gate order: input, forget, cell, output
            i, f, g, o = np.split(x[t] + w["weight_hh_l0"] @ h, 4)
            c = _sigmoid(f) * c + _sigmoid(i) * np.tanh(g)
            h = _sigmoid(o) * np.tanh(c)
            out[t] = _sigmoid(h @ w["head_w"] + w["head_b"][0])
        return out

    def state(self) -> dict[str, np.ndarray]:
        return {"mean": self.norm.mean, "std": self.norm.std, **self.weights}

    @classmethod
    def from_state(cls, s: dict[str, np.ndarray]) -> LSTMProbe:
        det = cls(hidden=int(s["weight_hh_l0"].shape[1]))
        det.norm = _Standardise(None, s["mean"], s["std"])
        det.weights = {k: v for k, v in s.items() if k not in ("mean", "std")}
        return det


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-z))


DETECTORS: dict[str, Any] = {d.name: d for d in (MLPProbe, LSTMProbe, Mahalanobis, KNN,
                                                  SAEReconstruction, ActionConsistency,
                                                  ElapsedTime)}


def make_detector(name: str, seed: int = 0) -> Detector:
    """A fresh detector by name (DETECTORS), seeded where it draws."""
    if name not in DETECTORS:
        raise AnalysisError(f"unknown detector {name!r}; choose from {', '.join(DETECTORS)}")
    cls = DETECTORS[name]
    return cls(seed=seed) if name in ("mlp", "lstm", "knn", "sae") else cls()


def load_detector(name: str, state: dict[str, np.ndarray]) -> Detector:
    """A detector from its saved arrays."""
    if name == ElapsedTime.name:
        return ElapsedTime()
    if name not in DETECTORS:
        raise AnalysisError(f"unknown detector {name!r}; choose from {', '.join(DETECTORS)}")
    return DETECTORS[name].from_state(state)
