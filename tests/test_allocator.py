"""tap_core.allocator: the trainer's tensors come from memory glibc keeps mapped, which ends
most of each step's page faults and changes no number the trainer computes."""

from __future__ import annotations

import platform

import pytest

from tap_core.allocator import VARIABLE
from tap_core.bench import HERE, in_tree

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc")

TRAIN = """import hashlib, json, resource, sys, tempfile
from tap_core.allocator import keep_freed_memory
from tap_core.bench.train import write_random_episodes
from tap_core.train import TrainConfig, setup, train_step
with tempfile.TemporaryDirectory() as root:
    write_random_episodes(root)
    s = setup(TrainConfig(data=[root], out=root + "/run", steps=100, val_fraction=0.0,
                          model={"dropout": 0.1}, stage=sys.argv[1]))
    for i in range(len(s.train_ds)):  # every frame decoded into the cache before any count
        s.train_ds[i]
    losses = [train_step(s, step) for step in range(5)]
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    losses += [train_step(s, step) for step in range(5, 9)]
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / 4
digest = hashlib.sha256()
for name, value in sorted(s.policy.state_dict().items()):
    digest.update(name.encode() + value.contiguous().numpy().tobytes())
print(json.dumps({"applied": keep_freed_memory(), "faults": faults,
                  "weights": digest.hexdigest(), "losses": losses}))
"""


def _train(stage: str, malloc: str | None) -> dict:
    """TRAIN in a fresh process; TAP_MALLOC set to `malloc`, or empty (the default) for None."""
    return in_tree(HERE, TRAIN, [stage], {VARIABLE: malloc or ""})


@pytest.mark.parametrize("stage", ["inverse_dynamics", "behavior_cloning"])
def test_the_step_reuses_freed_memory_and_trains_the_same_bit_for_bit(stage):
    """Nine steps at the default model config (maps above glibc's thresholds), augmented,
    with dropout, the frame cache filled first and faults counted over the last four: the
    setting applied (TAP_MALLOC=glibc leaves glibc's own, and says so), and the same losses
    and final weights, byte for byte. Stage 1's step under glibc's settings faults its maps in
    every time, so with the setting it takes at most a quarter of those faults (measured in
    4 runs: 0.5-1,665 against 10,700-20,400). Stage 2's smaller step is not compared: glibc's
    sliding thresholds sometimes settle within nine steps (1.25 faults a step in one run,
    3,190-7,180 in four others)."""
    default, kept = _train(stage, "glibc"), _train(stage, None)
    assert default["applied"] is False and kept["applied"] is True
    if stage == "inverse_dynamics":
        assert kept["faults"] < 0.25 * default["faults"], (kept["faults"], default["faults"])
    assert len(kept["losses"]) == 9
    assert (kept["losses"], kept["weights"]) == (default["losses"], default["weights"])
