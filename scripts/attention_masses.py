"""Grad-CAM region masses and the pointing game of an experiment's three checkpoints, as the
docs/results.md reports them:

    python scripts/attention_masses.py runs/exp7            # expert episodes on test seeds
    python scripts/attention_masses.py runs/exp4 --demos    # the first training demos instead

By default the frames are scripted-expert episodes recorded here on the first `test` seeds
(tap_core.evaluation.protocol.SPLITS) of each real-world task, standard scene, with their
segmentation: scenes no model was trained or selected on. Stage 2 and BC are the checkpoints
the experiment selected on val (runs/<run>/selected) when it has them, else final.
"""

import sys
from pathlib import Path

from tap_core import checkpoint
from tap_core.attention.regions import measure_episodes, pointing_summary, summarize_masses
from tap_core.data.collect import expert_episode
from tap_core.data.episode import Episode, list_episodes, read_episode, read_meta
from tap_core.evaluation.protocol import SPLITS

TASKS = ("put_carrot_on_plate", "push_pumpkin_left")
PER_TASK = 6


def policy_path(root: Path, run: str) -> Path:
    selected = root / "runs" / run / "selected.safetensors"
    return selected if selected.is_file() else root / "runs" / run / "final.safetensors"


def test_episodes() -> list[tuple[str, Episode]]:
    """Expert episodes with segmentation on the first PER_TASK test seeds of each task."""
    return [(f"{task}-test-{seed}", expert_episode(task, seed=seed))
            for task in TASKS for seed in SPLITS["test"][:PER_TASK]]


def demo_episodes(root: Path) -> list[tuple[str, Episode]]:
    picked: dict[str, list] = {task: [] for task in TASKS}
    for path in list_episodes(root / "data" / "expert"):
        meta = read_meta(path)
        if meta["task"] in picked and meta["has_seg"] and len(picked[meta["task"]]) < PER_TASK:
            picked[meta["task"]].append(path)
    return [(p.name, read_episode(p)) for paths in picked.values() for p in paths]


def main(root: Path, demos: bool) -> None:
    models = {name: checkpoint.load(policy_path(root, run)) for name, run in
              (("Stage 1", "stage1"), ("Stage 2", "stage2"), ("Standard BC", "bc"))}
    episodes = demo_episodes(root) if demos else test_episodes()
    records, segs = measure_episodes(models, episodes)
    print(sum(len(s) for s in segs), "frames of", len(episodes),
          "training demos" if demos else "expert episodes on test seeds")
    print(summarize_masses(records, segs).round(4).to_string())
    print(pointing_summary(records).round(4).to_string())


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    main(Path(args[0] if args else "runs/experiment"), "--demos" in sys.argv)
