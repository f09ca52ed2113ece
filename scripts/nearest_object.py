"""Which object each rollout went for: the object nearest (in the table plane) to the gripper at
its lowest point, counted over a folder of evaluation traces, as docs/results.md reports it:

    python scripts/nearest_object.py fixtures/eval/traces/tap_stage2/put_carrot_on_plate/standard
"""

import collections
import sys
from pathlib import Path

import numpy as np

from tap_core.data.trace import load_trace


def main(folder: str, target: str = "carrot", skip: tuple[str, ...] = ("plate",)) -> None:
    files = sorted(Path(folder).rglob("*.npz"))
    if not files:
        raise SystemExit(f"no traces (*.npz) under {folder}")
    nearest, to_target = collections.Counter(), []
    for path in files:
        trace = load_trace(path)
        low = int(trace.ee_pos[:, 2].argmin())
        dist = {name: float(np.linalg.norm(trace.ee_pos[low, :2] - pos[low, :2]))
                for name, pos in trace.object_pos.items() if name not in skip}
        nearest[min(dist, key=dist.get)] += 1
        to_target.append(dist[target] * 100)
    print(f"{len(files)} traces; nearest object at the gripper's lowest point: {dict(nearest)}")
    print(f"{target}: median {np.median(to_target):.1f} cm from the gripper at that point")


if __name__ == "__main__":
    main(*sys.argv[1:2])
