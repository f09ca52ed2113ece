"""`tap train`: Stage 1 (inverse dynamics), Stage 2 or Standard BC (behavior cloning)."""

from __future__ import annotations

import argparse
import json

from tap_core.train import STAGES, TrainConfig, train


# ----------------------------------------------------------------------------- CLI
def _cmd(args: argparse.Namespace) -> int:
    model = json.loads(args.model_config) if args.model_config else {}
    cfg = TrainConfig(
        stage=args.stage, data=args.data, out=args.out, steps=args.steps,
        batch_size=args.batch_size, lr=args.lr, seed=args.seed, eval_every=args.eval_every,
        init_from=args.init_from, resume=args.resume, bf16=args.bf16,
        freeze_encoder=args.freeze_encoder, augment=args.augment, model=model,
        val_fraction=args.val_fraction,
    )
    path = train(cfg)
    print(f"[train] final checkpoint: {path}")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train Stage 1 (inverse_dynamics) or Stage 2 / BC")
    p.add_argument("--stage", choices=STAGES, required=True)
    p.add_argument("--data", nargs="+", required=True, help="dataset folders (holding episodes/)")
    p.add_argument("--init-from", help="checkpoint to start from (Stage 2: the Stage 1 one)")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-every", type=int, default=250, help="K: validate + checkpoint")
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast")
    p.add_argument("--freeze-encoder", action="store_true", help="Stage 1: keep phi fixed")
    p.add_argument("--augment", action="store_true", help="random shift + colour jitter")
    p.add_argument("--model-config", help='TapConfig overrides as JSON, e.g. \'{"d_model": 96}\'')
    p.set_defaults(func=_cmd)
