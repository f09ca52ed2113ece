"""Milliseconds per `tap_core.train.train_step` (batch 64, augmentation on, as the experiment
trains) over 4 random episodes on disk, steps 3-22 after a warm-up. Point PYTHONPATH at another
checkout to time its code on the same machine, interleaving the two:

    PYTHONPATH=OTHER_TREE python scripts/train_step_ms.py THREADS inverse_dynamics|behavior_cloning
"""

import sys
import tempfile
import time

import numpy as np
import torch

import tap_core
from tap_core.data.episode import Episode, write_episode
from tap_core.train import TrainConfig, setup, train_step

threads, stage = int(sys.argv[1]), sys.argv[2]
torch.set_num_threads(threads)
gen = np.random.default_rng(0)
with tempfile.TemporaryDirectory() as tmp:
    for i in range(4):
        frames = gen.integers(0, 256, (61, 128, 128, 3), dtype=np.uint8)
        write_episode(tmp, Episode(frames, gen.uniform(-1, 1, (60, 7)), np.zeros((61, 8)),
                                   instruction="put the carrot on the plate"), name=f"ep{i}")
    session = setup(TrainConfig(data=[tmp], out=f"{tmp}/run", steps=100, eval_every=10**6,
                                val_fraction=0.0, augment=True, stage=stage))
    for step in range(3):
        train_step(session, step)
    t0 = time.perf_counter()
    for step in range(3, 23):
        train_step(session, step)
    ms = (time.perf_counter() - t0) / 20 * 1000
print(f"{tap_core.__file__}: {stage}, {threads} thread(s): {ms:.1f} ms/step")
