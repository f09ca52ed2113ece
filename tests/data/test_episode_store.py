"""The compressed frame store: lossless, lazily decoded, indexable like the .npy it replaces,
and old .npy episodes still read."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tap_core.data.datasets import InverseDynamicsDataset
from tap_core.data.episode import (
    CHUNK_FRAMES,
    ChunkCache,
    CompressedArray,
    read_episode,
    write_compressed,
    write_episode,
)
from tap_core.data.resample import downsample
from tap_core.errors import DataError
from tests.conftest import square_episode

SAMPLES = Path(__file__).resolve().parents[2] / "fixtures" / "datasets" / "samples"


def _noisy_episode(steps: int = 21):
    """Frames of random noise (incompressible: any loss would show) with a segmentation."""
    ep = square_episode(np.random.default_rng(3), steps=steps)
    ep.frames = np.random.default_rng(4).integers(0, 256, ep.frames.shape, dtype=np.uint8)
    ep.seg = (ep.frames[..., 0] // 64).astype(np.uint8)
    return ep


def test_new_episodes_are_compressed_and_lossless(tmp_path):
    ep = _noisy_episode()
    path = write_episode(tmp_path, ep, name="z")
    assert sorted(p.name for p in path.iterdir()) == [
        "actions.npy", "frames.zst", "meta.json", "seg.zst", "states.npy"]
    meta = json.loads((path / "meta.json").read_text())
    assert (meta["format_version"], meta["storage"]) == (2, "zstd")
    back = read_episode(path)
    assert isinstance(back.frames, CompressedArray) and isinstance(back.seg, CompressedArray)
    assert back.frames.shape == ep.frames.shape and back.frames.dtype == np.uint8
    assert np.array_equal(np.asarray(back.frames), ep.frames)
    assert np.array_equal(np.asarray(back.seg), ep.seg)
    eager = read_episode(path, mmap=False)
    assert isinstance(eager.frames, np.ndarray) and np.array_equal(eager.frames, ep.frames)


@pytest.mark.parametrize("key", [0, 7, 8, 20, -1, slice(6, 10), slice(None, None, 5),
                                 slice(19, 30), np.array([15, 2, 2, 9]), (3, slice(2, 5), 1)])
def test_compressed_array_indexes_like_numpy(tmp_path, key):
    array = np.random.default_rng(0).integers(0, 256, (21, 6, 5, 3), dtype=np.uint8)
    write_compressed(tmp_path / "a.zst", array)
    lazy = CompressedArray(tmp_path / "a.zst", ChunkCache(0))
    assert np.array_equal(lazy[key], array[key])
    assert len(lazy) == 21 and lazy.ndim == 4


def test_ndarray_methods_decode(tmp_path):
    array = np.random.default_rng(1).integers(0, 256, (10, 4, 4, 3), dtype=np.uint8)
    write_compressed(tmp_path / "a.zst", array)
    lazy = CompressedArray(tmp_path / "a.zst")
    assert np.array_equal(lazy.astype(np.int32) - array, np.zeros(array.shape, np.int32))
    assert lazy.mean() == array.mean() and lazy.nbytes == array.nbytes
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        _ = lazy.nonsense


def test_out_of_range_and_read_only(tmp_path):
    write_compressed(tmp_path / "a.zst", np.zeros((3, 2, 2, 3), np.uint8))
    lazy = CompressedArray(tmp_path / "a.zst")
    with pytest.raises(IndexError, match="out of range"):
        lazy[3]
    with pytest.raises(ValueError):
        lazy[0][0, 0, 0] = 1  # a shared, cached chunk: read-only like a mode "r" memmap


def test_corrupt_file_names_itself(tmp_path):
    path = write_episode(tmp_path, _noisy_episode(), name="bad")
    (path / "frames.zst").write_bytes(b"not an array")
    with pytest.raises(DataError, match=r"frames\.zst is not a readable \.zst array"):
        read_episode(path)
    with pytest.raises(DataError, match="storage must be one of"):
        write_episode(tmp_path, _noisy_episode(), name="x", storage="png")


def test_npy_storage_reads_memory_mapped(tmp_path):
    ep = _noisy_episode()
    path = write_episode(tmp_path, ep, name="n", storage="npy")
    assert (path / "frames.npy").is_file() and not (path / "frames.zst").exists()
    assert json.loads((path / "meta.json").read_text())["format_version"] == 1
    old = read_episode(path)
    assert not old.frames.flags.writeable and old.frames.dtype == np.uint8  # memory-mapped
    assert np.array_equal(old.frames, ep.frames)


def test_cache_is_bounded_and_lru(tmp_path):
    array = np.zeros((4 * CHUNK_FRAMES, 8, 8, 3), np.uint8)
    write_compressed(tmp_path / "a.zst", array)
    chunk_bytes = CHUNK_FRAMES * 8 * 8 * 3
    cache = ChunkCache(2 * chunk_bytes)
    lazy = CompressedArray(tmp_path / "a.zst", cache)
    for t in (0, CHUNK_FRAMES, 2 * CHUNK_FRAMES, 0):
        lazy[t]
    assert cache.nbytes <= 2 * chunk_bytes
    assert (cache.hits, cache.misses) == (0, 4)  # chunk 0 was evicted by chunk 2
    lazy[2 * CHUNK_FRAMES + 1]
    assert cache.hits == 1
    with pytest.raises(DataError, match="max_bytes must be >= 0"):
        ChunkCache(-1)


def test_dataset_items_identical_for_both_storages(tmp_path):
    old = read_episode(SAMPLES / "episodes" / "play-s0-000000")
    write_episode(tmp_path / "z", old, name="play")
    write_episode(tmp_path / "n", old, name="play", storage="npy")
    ds_z, ds_n = InverseDynamicsDataset(tmp_path / "z"), InverseDynamicsDataset(tmp_path / "n")
    assert len(ds_z) == len(ds_n) == old.num_steps
    for i in (0, 7, 8, len(ds_n) - 1):
        for a, b in zip(ds_z[i], ds_n[i], strict=True):
            assert np.array_equal(a.numpy(), b.numpy())
    assert ds_z.frame_cache.misses > 0 and ds_n.frame_cache.misses == 0


def test_downsample_a_compressed_episode(tmp_path):
    ep = _noisy_episode(steps=20)
    back = read_episode(write_episode(tmp_path, ep, name="z"))
    assert np.array_equal(downsample(back, 5).frames, downsample(ep, 5).frames)
