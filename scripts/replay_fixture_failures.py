"""Count how many fixture failures replay, and how: every failure with a video in
fixtures/results.db is replayed at SIZE px (default 384) from the policy camera, without the
policy's agreement, and tallied by mode or by the reason it fell back.

    GALLIUM_DRIVER=softpipe .venv/bin/python scripts/replay_fixture_failures.py [SIZE] [EVERY]

EVERY > 1 replays every EVERY-th failure only (softpipe renders about ten times slower)."""

from __future__ import annotations

import collections
import shutil
import sys
import tempfile
from pathlib import Path

from tqdm import tqdm

from tap_core.errors import TapError
from tap_core.evaluation.replay import POLICY_CAMERA, ReplayConfig, replay_source, simulate
from tap_core.store import LabelStore, read_results
from tap_core.workspace import FIXTURES


def main(size: int = 384, every: int = 1) -> None:
    with tempfile.TemporaryDirectory() as tmp:  # a copy: the fixtures stay untouched
        shutil.copy2(FIXTURES / "results.db", Path(tmp) / "results.db")
        url = f"sqlite:///{Path(tmp) / 'results.db'}"
        df = read_results(url)
        ids = df[~df["success"].astype(bool) & df["video"].notna()]["id"].sort_values().tolist()
        store = LabelStore(url, read_only=True)
        episodes = [store.episode(int(i)) for i in ids[::every]]
        store.close()
    cfg = ReplayConfig(size=size, cameras=(POLICY_CAMERA,), segmentation=False, agreement=False)
    tally: collections.Counter = collections.Counter()
    refused = []
    for ep in tqdm(episodes, desc="failures", unit="episode"):
        try:
            replay = simulate(replay_source(ep, [FIXTURES]), cfg)
            tally[replay.mode] += 1
        except TapError as err:
            tally["refused"] += 1
            refused.append(f"episode {ep['id']}: {err}")
    print(f"{len(episodes)} fixture failures at {size} px: " +
          ", ".join(f"{n} {mode}" for mode, n in tally.most_common()))
    for line in refused:
        print(f"  {line}")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
