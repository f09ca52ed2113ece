"""`tap figures attention --stage1 CKPT --stage2 CKPT [--bc CKPT] --episodes ... --out fig.pdf`
(rows: the chosen frames of the given episodes)."""

from __future__ import annotations

import argparse
from pathlib import Path

from tap_core.attention.figures import (
    attention_grid,
    attention_video,
    collect_episodes,
    episode_maps,
    grid_rows,
    rerun_recording,
)
from tap_core.attention.gradcam import METHODS, NORMALISATIONS, TARGETS, AttentionConfig
from tap_core.errors import AnalysisError
from tap_core.plotting import FORMATS, figure_bytes


def _cmd_attention(args: argparse.Namespace) -> int:
    from tap_core import checkpoint

    out = Path(args.out)
    fmt = out.suffix.lstrip(".").lower()
    if fmt not in FORMATS:
        raise AnalysisError(f"--out {out}: unknown figure format {fmt!r}; allowed: "
                            f"{', '.join(FORMATS)}")
    models = {"Stage 1": checkpoint.load(args.stage1), "Stage 2": checkpoint.load(args.stage2)}
    if args.bc:
        models["Standard BC"] = checkpoint.load(args.bc)
    config = AttentionConfig(target=args.target, method=args.method, layer=args.layer,
                             smoothgrad_samples=args.smoothgrad)
    episodes = collect_episodes(args.episodes)[: args.max_episodes]
    rows = grid_rows(models, episodes, args.frames, config=config)
    data = figure_bytes(attention_grid(rows, list(models), args.normalisation), fmt)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(data)
    print(f"wrote {out} ({len(rows)} rows x {len(models) + 1} columns)")
    if args.video or args.rrd:
        name, ep = episodes[0]
        maps = episode_maps(models, ep, config=config)
        if args.video:
            Path(args.video).write_bytes(attention_video(ep.frames, maps, fps=ep.control_hz))
            print(f"wrote {args.video} (episode {name})")
        if args.rrd:
            Path(args.rrd).write_bytes(rerun_recording(ep, maps))
            print(f"wrote {args.rrd} (episode {name}); open with `rerun {args.rrd}`")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    """`tap figures attention ...`."""
    p = sub.add_parser("figures", help="export publication figures")
    kinds = p.add_subparsers(dest="figure", required=True)
    a = kinds.add_parser("attention", help="frame | Stage 1 | Stage 2 (| BC) Grad-CAM grid")
    a.add_argument("--stage1", required=True, help="Stage 1 (inverse dynamics) checkpoint")
    a.add_argument("--stage2", required=True, help="Stage 2 (behaviour cloning) checkpoint")
    a.add_argument("--bc", help="Standard BC checkpoint (optional third column)")
    a.add_argument("--episodes", nargs="+", required=True,
                   help="episode folders or dataset roots (rows)")
    a.add_argument("--frames", nargs="*", type=int, default=[],
                   help="frame indices per episode (default: the middle step)")
    a.add_argument("--max-episodes", type=int, default=8, help="at most this many episodes")
    a.add_argument("--target", default="action_direction",
                   help=f"{', '.join(TARGETS)} or dim:k")
    a.add_argument("--method", default="gradcam", choices=METHODS)
    a.add_argument("--layer", default="feature_layer", help="spatial layer inside phi")
    a.add_argument("--smoothgrad", type=int, default=0, help="SmoothGrad samples (0: off)")
    a.add_argument("--normalisation", default="shared", choices=NORMALISATIONS)
    a.add_argument("--out", required=True, help="figure file: .png (300 dpi), .pdf or .svg")
    a.add_argument("--video", help="also write an attention-over-time MP4 of the first episode")
    a.add_argument("--rrd", help="also write a Rerun recording of the first episode")
    a.set_defaults(func=_cmd_attention)
