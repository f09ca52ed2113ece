"""Grad-CAM region masses of an experiment's three checkpoints over 12 of its expert demos (the
first 6 with segmentation of each real-world task), as the README reports them:

    python scripts/attention_masses.py runs/exp4
"""

import sys

from tap_core import checkpoint
from tap_core.attention.regions import measure_episode, pointing_summary, summarize_masses
from tap_core.data.episode import list_episodes, read_episode, read_meta

TASKS = ("put_carrot_on_plate", "push_pumpkin_left")
PER_TASK = 6


def main(root: str) -> None:
    models = {"Stage 1": checkpoint.load(f"{root}/runs/stage1/final.safetensors"),
              "Stage 2": checkpoint.load(f"{root}/runs/stage2/final.safetensors"),
              "Standard BC": checkpoint.load(f"{root}/runs/bc/final.safetensors")}
    picked: dict[str, list] = {task: [] for task in TASKS}
    for path in list_episodes(f"{root}/data/expert"):
        meta = read_meta(path)
        if meta["task"] in picked and meta["has_seg"] and len(picked[meta["task"]]) < PER_TASK:
            picked[meta["task"]].append(path)
    records, segs = [], []
    for path in (p for paths in picked.values() for p in paths):
        found, seg = measure_episode(models, read_episode(path), path.name)
        records += found
        segs.append(seg)
    print(sum(len(s) for s in segs), "frames of", sum(map(len, picked.values())), "episodes")
    print(summarize_masses(records, segs).round(4).to_string())
    print(pointing_summary(records).round(4).to_string())


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "runs/experiment")
