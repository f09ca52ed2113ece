"""A training batch: items of a dataset stacked as float frames in [0, 1] (channels-last
(B, 3, H, W)), the batch's indices drawn from (seed, step, rank), and the augmentation of its
frames (random shift and brightness / contrast jitter, one draw per sample).

`Prefetcher` prepares the next batches on one background thread while the current step
runs: zstd, numpy and torch release the GIL, so the two overlap on two cores. A batch's
randomness comes only from its own (seed, step, rank) generators, so a batch prepared ahead
is bit for bit the batch prepared in turn.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Generic, TypeVar

import numpy as np
import torch

from tap_core.model import Stage
from tap_core.seeding import rng, torch_step_seed


def get_batch(ds, indices: np.ndarray, stage: Stage, scaled: bool = True):
    """Stack items into (obs, goal, actions); frames (B, 3, H, W) in channels-last memory (the
    episodes' own (B, H, W, 3) layout: no transposed copy, and the layout phi's patch
    embedding reads fastest), as float in [0, 1], or with `scaled=False` the stored uint8
    (what `augment` shifts: a quarter of the bytes)."""
    items = [ds[int(i)] for i in indices]
    frames = _to_float if scaled else _channels_last
    obs = frames(np.stack([it[0].numpy() for it in items]))
    actions = torch.stack([it[2] for it in items])
    if stage == Stage.INVERSE_DYNAMICS:
        goal = frames(np.stack([it[1].numpy() for it in items]))
    else:
        goal = [it[1] for it in items]
    return obs, goal, actions


def _channels_last(frames: np.ndarray) -> torch.Tensor:
    """(B, H, W, 3) -> a (B, 3, H, W) view with channels-last strides."""
    return torch.from_numpy(frames).permute(0, 3, 1, 2)


def _to_float(frames: np.ndarray) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, H, W) in [0, 1], channels-last strides."""
    return _channels_last(frames).float().div_(255.0)


def augment(frames: torch.Tensor, generator: torch.Generator, pad: int = 4) -> torch.Tensor:
    """Random shift (replicate-pad by `pad`, then crop) and brightness/contrast jitter, per
    sample; (B, C, H, W) in, as float in [0, 1] or as stored (uint8, scaled here by 1 / 255),
    channels-last float (B, C, H, W) out.

    The shift is a copy per sample (`_shift`) on the frames as given, before any float
    conversion: uint8 frames move a quarter of the bytes, and scaling after the shift gives
    the same floats as before it."""
    b, c, h, w = frames.shape
    dx = torch.randint(0, 2 * pad + 1, (b,), generator=generator)
    dy = torch.randint(0, 2 * pad + 1, (b,), generator=generator)
    brightness = 1 + 0.2 * (torch.rand(b, 1, 1, 1, generator=generator) - 0.5)
    contrast = 1 + 0.2 * (torch.rand(b, 1, 1, 1, generator=generator) - 0.5)
    src = frames.permute(0, 2, 3, 1).numpy()  # (B, H, W, C): a view for channels-last frames
    shifted = np.empty(src.shape, src.dtype)
    for i in range(b):
        _shift(shifted[i], src[i], int(dy[i]) - pad, int(dx[i]) - pad)
    out = torch.from_numpy(shifted)
    if out.dtype == torch.uint8:
        out = out.float().div_(255.0)
    mean = out.mean(dim=(1, 2, 3), keepdim=True)
    # (out - mean) * contrast + mean * brightness, in place
    out = out.mul_(contrast).add_(mean * (brightness - contrast)).clamp_(0, 1)
    return out.permute(0, 3, 1, 2)


def _shift(out: np.ndarray, src: np.ndarray, dy: int, dx: int) -> None:
    """out[r, c] = src[clamp(r + dy), clamp(c + dx)] for (H, W, C) arrays: the frame shifted
    by (dy, dx), its edge rows and columns repeated where the shift leaves the frame (a
    replicate-padded crop). The rows and columns that read inside the frame are one block
    copy; the rest repeat the block's edge, rows first, then whole columns."""
    h, w = src.shape[:2]
    r0, r1 = max(0, -dy), h - max(0, dy)  # the rows of out that read a row of src
    c0, c1 = max(0, -dx), w - max(0, dx)
    out[r0:r1, c0:c1] = src[r0 + dy:r1 + dy, c0 + dx:c1 + dx]
    out[:r0, c0:c1] = out[r0:r0 + 1, c0:c1]
    out[r1:, c0:c1] = out[r1 - 1:r1, c0:c1]
    out[:, :c0] = out[:, c0:c0 + 1]
    out[:, c1:] = out[:, c1 - 1:c1]


def augment_batch(obs, goal, stage: Stage, generator: torch.Generator):
    """Augment a batch's frames. Stage 1 gives both frames of a pair one shift and jitter:
    independent shifts would fake motion that the inverse-dynamics target does not contain."""
    if stage == Stage.INVERSE_DYNAMICS:
        return augment(torch.cat([obs, goal], dim=1), generator).chunk(2, dim=1)
    return augment(obs, generator), goal


def batch_indices(seed: int, step: int, rank: int, n: int, size: int) -> np.ndarray:
    """The `size` dataset indices of a step's batch on one process: the same on a resume."""
    return rng(seed, step, rank).integers(0, n, size)


def train_batch(ds, stage: Stage, seed: int, step: int, rank: int, size: int,
                augmented: bool):
    """(obs, goal, actions) of a training step on one process: its indices, frames and (with
    `augmented`) their augmentation. Every draw comes from generators of (seed, step, rank),
    none from torch's global one (the step's dropout), so it may be prepared on another
    thread, ahead of the step, and still be this step's batch bit for bit."""
    idx = batch_indices(seed, step, rank, len(ds), size)
    obs, goal, actions = get_batch(ds, idx, stage, scaled=not augmented)
    if augmented:
        gen = torch.Generator().manual_seed(torch_step_seed(seed, step, rank))
        obs, goal = augment_batch(obs, goal, stage, gen)
    return obs, goal, actions


# ----------------------------------------------------------------------------- prefetch
Item = TypeVar("Item")
Value = TypeVar("Value")

_VALUE, _ERROR, _DONE = "value", "error", "done"  # what the producer queues


class Prefetcher(Generic[Item, Value]):
    """`produce(item)` for each item in order, up to `depth` results ahead on one background
    thread; `depth=0` produces each when asked, on the caller's thread.

    Use it as a context manager: leaving the block (at the end, on `break` or on an exception)
    stops and joins the thread. An exception raised by `produce` is raised by the `next` call
    that would have returned its result, as itself."""

    def __init__(self, produce: Callable[[Item], Value], items: Iterable[Item], depth: int = 2):
        if depth < 0:
            raise ValueError(f"depth must be >= 0, got {depth}")
        self._produce, self._items = produce, iter(items)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, depth))
        if depth:
            self._thread = threading.Thread(target=self._run, name="tap-prefetch", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        try:
            for item in self._items:
                if self._stop.is_set():
                    return
                self._queue.put((_VALUE, self._produce(item)))
        except BaseException as err:  # handed to the consumer, raised there
            self._queue.put((_ERROR, err))
            return
        self._queue.put((_DONE, None))

    def __iter__(self) -> Iterator[Value]:
        return self

    def __next__(self) -> Value:
        if self._thread is None:
            return self._produce(next(self._items))
        if self._stop.is_set():
            raise StopIteration
        kind, value = self._queue.get()
        if kind == _VALUE:
            return value
        self.close()
        if kind == _ERROR:
            raise value
        raise StopIteration

    def close(self) -> None:
        """Stop the producer and wait for it (it finishes the item it is on, at most)."""
        self._stop.set()
        if self._thread is None:
            return
        while self._thread.is_alive():
            try:  # make room: a producer blocked on a full queue then sees the stop
                self._queue.get(timeout=0.05)
            except queue.Empty:
                pass
        self._thread.join()

    def __enter__(self) -> Prefetcher[Item, Value]:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
