import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tap_core.data.datasets import BehaviorCloningDataset, InverseDynamicsDataset, auto_cache_mb
from tap_core.data.episode import Episode, list_episodes, read_episode, write_episode
from tap_core.data.resample import compose_actions, downsample
from tap_core.errors import DataError
from tests.conftest import square_episode


def test_write_read_round_trip(tmp_path):
    ep = square_episode(np.random.default_rng(0), instruction="go", source="expert", task="sq")
    ep.seg = np.ones(ep.frames.shape[:3], np.uint8)
    path = write_episode(tmp_path, ep, name="a")
    back = read_episode(path)
    assert np.array_equal(back.frames, ep.frames) and np.array_equal(back.seg, ep.seg)
    assert np.array_equal(back.actions, ep.actions)
    assert (back.instruction, back.task, back.source) == ("go", "sq", "expert")
    with pytest.raises(DataError, match="already exists"):
        write_episode(tmp_path, ep, name="a")


def test_crash_mid_write_leaves_nothing_visible(tmp_path, monkeypatch):
    ep = square_episode(np.random.default_rng(0))
    write_episode(tmp_path, ep, name="good")

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr("tap_core.data.episode.os.rename", boom)
    with pytest.raises(OSError):
        write_episode(tmp_path, ep, name="bad")
    assert [p.name for p in list_episodes(tmp_path)] == ["good"]
    assert not any(p.name.startswith(".tmp") for p in (tmp_path / "episodes").iterdir())


@pytest.mark.parametrize("field,value,match", [
    ("actions", np.zeros((5, 6)), r"\(T, 7\)"),
    ("frames", np.zeros((5, 8, 8, 3), np.uint8), "T\\+1"),
    ("source", "teleop", "source"),
])
def test_an_episode_with_a_malformed_array_is_refused(field, value, match):
    ep = square_episode(np.random.default_rng(0), steps=5)
    kwargs = {k: getattr(ep, k) for k in ("frames", "actions", "states", "source")}
    kwargs[field] = value
    with pytest.raises(DataError, match=match):
        Episode(**kwargs)


def test_dataset_counts_and_skip_report(square_data):
    id_ds = InverseDynamicsDataset(square_data)
    bc_ds = BehaviorCloningDataset(square_data)
    assert len(id_ds) == 34 * 20 and id_ds.skipped.total == 0
    assert len(bc_ds) == 4 * 20
    assert bc_ds.skipped.reasons == {"no instruction (task-agnostic data; used by Stage 1 only)": 30}
    assert "skipped 30 episodes" in str(bc_ds.skipped)
    o, n, a = id_ds[25]  # episode 1, step 5
    ep = read_episode(id_ds.episodes[1])
    assert np.array_equal(o.numpy(), ep.frames[5]) and np.array_equal(n.numpy(), ep.frames[6])
    assert np.array_equal(a.numpy(), ep.actions[5])
    frame, text, _ = bc_ds[0]
    assert text == "move the square" and frame.shape == (32, 32, 3)


def test_dataset_skips_wrong_rate_and_size(tmp_path):
    rng = np.random.default_rng(0)
    write_episode(tmp_path, square_episode(rng), name="ok")
    fast = square_episode(rng)
    fast.control_hz = 25.0
    write_episode(tmp_path, fast, name="fast")
    write_episode(tmp_path, square_episode(rng, size=48), name="big")
    ds = InverseDynamicsDataset(tmp_path, image_size=32)
    assert ds.episodes[0].name == "ok" and ds.skipped.total == 2
    with pytest.raises(DataError, match="no usable episodes"):
        BehaviorCloningDataset(tmp_path)


def test_compose_actions_25_to_5_hz():
    rng = np.random.default_rng(0)
    acts = np.c_[rng.normal(0, 0.01, (5, 3)), rng.normal(0, 0.1, (5, 3)), rng.uniform(0, 1, 5)]
    out = compose_actions(acts)
    assert np.allclose(out[:3], acts[:, :3].sum(0), atol=1e-6)
    expected = Rotation.identity()
    for rv in acts[:, 3:6]:
        expected = Rotation.from_rotvec(rv) * expected
    assert np.allclose(Rotation.from_rotvec(out[3:6]).as_matrix(), expected.as_matrix(), atol=1e-6)
    assert out[6] == np.float32(acts[-1, 6])
    # rotations about one axis simply add
    same_axis = np.zeros((5, 7))
    same_axis[:, 5] = 0.1
    assert np.allclose(compose_actions(same_axis)[3:6], [0, 0, 0.5], atol=1e-6)


def test_downsampling_keeps_every_kth_frame_and_sums_the_translations():
    ep = square_episode(np.random.default_rng(0), steps=23)
    ep.control_hz = 25.0
    low = downsample(ep, 5)
    assert low.num_steps == 4 and low.control_hz == 5.0 and len(low.frames) == 5
    assert np.array_equal(low.frames[1], ep.frames[5])
    assert np.allclose(low.actions[0, :2], ep.actions[:5, :2].sum(0), atol=1e-5)
    assert low.meta["dropped_tail_steps"] == 3
    with pytest.raises(DataError, match="shorter than one"):
        downsample(square_episode(np.random.default_rng(1), steps=3), 5)


def test_the_default_cache_holds_the_decoded_dataset_up_to_a_quarter_of_memory():
    meta = {"num_steps": 60, "image_shape": [128, 128, 3]}
    one = 61 * 128 * 128 * 3 / 2**20
    assert auto_cache_mb([meta] * 10) == pytest.approx(10 * one * 1.05 + 16)
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20
    assert auto_cache_mb([meta] * 10**6) == pytest.approx(total / 4)
