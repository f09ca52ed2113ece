"""How far a Stage 1's `--until-r2` check can sit from the R² it stands for: one checkpoint,
every transition of its run's own validation split, scored on the whole split, on the fixed
`val_samples` transitions the check uses, and over random subsets of that size and of 4,096,
as docs/results.md ("Stage 1 against its own objective") reports it:

    python scripts/until_r2_check_noise.py runs/stage1_conv/step-00025000.safetensors
"""

import json
import sys

import numpy as np
import torch

from tap_core import checkpoint
from tap_core.data.batches import get_batch
from tap_core.seeding import rng
from tap_core.train import TRANSLATION, TrainConfig, build_datasets, r2_scores


def main(path: str, draws: int = 500, threshold: float = 0.8) -> None:
    fields = checkpoint.read_sidecar(path)["provenance"]["train_config"]
    cfg = TrainConfig(**{k: v for k, v in fields.items() if k in TrainConfig.__dataclass_fields__})
    policy = checkpoint.load(path).eval()
    _, val, _ = build_datasets(cfg, policy.cfg.image_size)
    if val is None:
        raise SystemExit(f"{path}: its run held no validation split out")
    preds, targets = [], []
    with torch.no_grad():
        for start in range(0, len(val), cfg.batch_size):
            obs, goal, actions = get_batch(val, np.arange(start, min(start + cfg.batch_size,
                                                                     len(val))), cfg.stage)
            preds.append(policy.denormalize(policy(obs, next_obs=goal))[:, :3].double().numpy())
            targets.append(actions[:, :3].double().numpy())
    y, pred = np.concatenate(targets), np.concatenate(preds)
    n = len(y)
    fixed = rng(cfg.seed, 999).permutation(n)[: cfg.val_samples]  # train.validate's subset
    draw = np.random.default_rng(0)

    def spread(size: int) -> np.ndarray:
        return np.array([r2_scores(y[i], pred[i]) for i in
                         (draw.choice(n, size, replace=False) for _ in range(draws))])

    def named(values: np.ndarray) -> dict[str, float]:
        return dict(zip(TRANSLATION, values.round(4).tolist(), strict=True))

    k, big = min(cfg.val_samples, n), min(4096, n)  # the check's size, and a larger one
    small = spread(k)
    report = {"checkpoint": path, "val_transitions": n, "val_episodes": len(val.episodes),
              "check_transitions": k, "whole_split": named(r2_scores(y, pred)),
              "the_check": named(r2_scores(y[fixed], pred[fixed])),
              "sd_of_random_check_size": named(small.std(0)),
              f"sd_of_random_{big}": named(spread(big).std(0)),
              f"share_of_random_check_size_meeting_{threshold:g}":
                  round(float((small >= threshold).all(1).mean()), 3)}
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main(*sys.argv[1:2])
