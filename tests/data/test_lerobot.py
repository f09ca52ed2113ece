"""LeRobot v3.0 export / import with pyarrow + PyAV: round trips, layout, bad inputs."""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import zlib

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tap_core.bench import lerobot as bench_lerobot
from tap_core.data.episode import Episode, list_episodes, read_episode
from tap_core.data.lerobot import (
    available_video_codecs,
    export_lerobot,
    import_lerobot,
    read_lerobot_info,
)
from tap_core.data.lerobot import import_ as imp
from tap_core.errors import DataError
from tap_core.sim import make_env, make_expert

INSTR = "lift the green block"


@pytest.fixture(scope="module")
def sim_episodes():
    """Two short real sim episodes (expert, 64 px) and one synthetic play episode."""
    out = []
    for seed, steps in ((0, 8), (1, 6)):
        env = make_env("lift_block", seed=seed, image_size=64)
        obs = env.reset()
        expert = make_expert(env)
        frames, states, actions = [obs.rgb], [obs.state], []
        for _ in range(steps):
            a = expert.act(obs)
            obs, info = env.step(a)
            frames.append(obs.rgb)
            states.append(obs.state)
            actions.append(a)
        env.close()
        out.append(Episode(frames=np.stack(frames), actions=np.stack(actions),
                           states=np.stack(states), instruction=env.instruction,
                           task="lift_block", source="expert", seed=seed,
                           meta={"success": seed == 0, "scenario": "standard"}))
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:64, :64]
    frames = np.stack([np.stack([(xx * 3 + 5 * i) % 256, (yy * 2) % 256,
                                 np.full_like(xx, 60 + 4 * i)], -1) for i in range(5)])
    out.append(Episode(frames=frames.astype(np.uint8), actions=rng.uniform(-0.05, 0.05, (4, 7)),
                       states=rng.normal(size=(5, 13)), source="play", control_hz=5.0))
    return out


@pytest.fixture(scope="module")
def exported(sim_episodes, tmp_path_factory):
    root = tmp_path_factory.mktemp("lr") / "ds"
    cols = {1: {"tap.failure_category": "execution", "tap.failure_subtype": "grasp_slip",
                "tap.suggestion": "gripper closed early"}}
    return export_lerobot(sim_episodes, root, episode_columns=cols)


def _mae(a, b):
    return float(np.abs(a.astype(np.int32) - b.astype(np.int32)).mean())


def test_layout_matches_lerobot_v30(exported, sim_episodes):
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 5
    assert info["total_episodes"] == 3 and info["total_tasks"] == 2
    assert info["total_frames"] == sum(len(e.frames) for e in sim_episodes)
    assert info["chunks_size"] == 1000 and info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    cam = info["features"]["observation.images.image"]
    assert cam["dtype"] == "video" and cam["shape"] == [64, 64, 3]
    assert cam["names"] == ["height", "width", "channels"]
    assert cam["info"]["video.pix_fmt"] == "yuv420p"
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert key in info["features"]
    data = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    for col in ("observation.state", "action", "timestamp", "frame_index", "episode_index",
                "index", "task_index"):
        assert col in data.column_names
    assert data.column("index").to_pylist() == list(range(info["total_frames"]))
    eps = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["dataset_from_index"] for e in eps] == [0, 9, 16]
    key = "videos/observation.images.image/"
    assert eps[1][key + "from_timestamp"] == pytest.approx(eps[0][key + "to_timestamp"])
    assert eps[0][key + "file_index"] == eps[2][key + "file_index"] == 0  # one shared MP4
    assert eps[1]["tap.failure_category"] == "execution" and eps[0]["tap.success"] is True
    tasks = pq.read_table(exported / "meta/tasks.parquet").to_pandas()
    assert tasks.loc[INSTR, "task_index"] == 0
    stats = json.loads((exported / "meta/stats.json").read_text())
    assert set(stats["action"]) >= {"min", "max", "mean", "std", "count"}
    assert np.asarray(stats["observation.images.image"]["mean"]).shape == (3, 1, 1)
    summary = read_lerobot_info(exported)
    assert summary["episodes"] == 3 and summary["cameras"] == ["observation.images.image"]
    assert summary["tasks"] == [INSTR, ""]


def test_export_then_import_gives_back_the_same_frames_and_actions(exported, sim_episodes,
                                                                   tmp_path):
    paths = import_lerobot(exported, tmp_path / "imported")
    assert len(paths) == 3
    for path, ep in zip(paths, sim_episodes, strict=True):
        got = read_episode(path)
        assert got.frames.shape == ep.frames.shape
        np.testing.assert_array_equal(got.actions, ep.actions)
        np.testing.assert_array_equal(got.states, ep.states)
        assert _mae(got.frames, ep.frames) < 4.0
        assert got.instruction == ep.instruction and got.source == ep.source
        assert got.task == ep.task and got.seed == ep.seed and got.control_hz == 5.0
    first, second, play = (read_episode(p) for p in paths)
    assert first.meta["success"] is True and first.meta["scenario"] == "standard"
    assert second.meta["success"] is False
    cols = second.meta["lerobot"]["columns"]
    assert cols["tap.failure_category"] == "execution" and cols["tap.suggestion"]
    assert "success" not in play.meta and play.source == "play" and play.instruction == ""
    small = import_lerobot(exported, tmp_path / "small", image_size=32, episodes=[2])
    assert read_episode(small[0]).frames.shape == (5, 32, 32, 3)
    with pytest.raises(DataError, match="were imported into .* already"):
        import_lerobot(exported, tmp_path / "imported")


@pytest.mark.parametrize("codec", ["libx264", "libsvtav1"])
def test_each_codec_exports_the_same_bytes_twice_and_drop_mode_keeps_t_frames(sim_episodes,
                                                                              tmp_path, codec):
    if codec not in available_video_codecs():
        pytest.skip(f"{codec} not in this PyAV build")
    a = export_lerobot(sim_episodes[:2], tmp_path / "a", codec=codec, last_frame="drop")
    b = export_lerobot(sim_episodes[:2], tmp_path / "b", codec=codec, last_frame="drop")
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    info = read_lerobot_info(a)
    assert info["video_codecs"]["observation.images.image"] == ("h264" if codec == "libx264"
                                                                else "av1")
    got = [read_episode(p) for p in import_lerobot(a, tmp_path / "imp")]
    for g, ep in zip(got, sim_episodes[:2], strict=True):
        t = ep.num_steps  # drop: T frames and T - 1 actions come back
        assert g.frames.shape[0] == t
        np.testing.assert_array_equal(g.actions, ep.actions[: t - 1])
        assert _mae(g.frames, ep.frames[:t]) < 4.0


def test_a_foreign_dataset_takes_success_from_next_success_at_any_frame(exported, tmp_path):
    root = tmp_path / "foreign"
    shutil.copytree(exported, root)
    path = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(path).drop_columns(["tap.action_is_pad", "next.done"])
    succ = np.zeros(t.num_rows, dtype=bool)
    succ[5] = True  # inside episode 0
    pq.write_table(t.append_column("next.success", pa.array(succ)), path)
    epath = root / "meta/episodes/chunk-000/file-000.parquet"
    e = pq.read_table(epath)
    e = e.drop_columns([c for c in e.column_names if c.startswith("tap.")])
    pq.write_table(e, epath)
    got = [read_episode(p) for p in import_lerobot(root, tmp_path / "imp")]
    assert [g.meta.get("success") for g in got] == [True, False, False]
    assert [g.source for g in got] == ["expert", "expert", "play"]
    assert got[0].actions.shape == (8, 7)  # N frames -> N - 1 actions


def _broken(exported, tmp_path, name):
    root = tmp_path / name
    shutil.copytree(exported, root)
    return root


def _edit_info(root, **changes):
    info = json.loads((root / "meta/info.json").read_text())
    for k, v in changes.items():
        if v is None:
            info.pop(k, None)
        else:
            info[k] = v
    (root / "meta/info.json").write_text(json.dumps(info))


def test_bad_datasets_raise_data_error_naming_the_file(exported, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(DataError, match="does not exist"):
        import_lerobot(tmp_path / "nowhere", out)
    root = _broken(exported, tmp_path, "noinfo")
    (root / "meta/info.json").unlink()
    with pytest.raises(DataError, match=r"info\.json"):
        import_lerobot(root, out)
    root = _broken(exported, tmp_path, "v21")
    _edit_info(root, codebase_version="v2.1")
    with pytest.raises(DataError, match=r"info\.json.*v2\.1"):
        import_lerobot(root, out)
    root = _broken(exported, tmp_path, "nodata")
    (root / "data/chunk-000/file-000.parquet").unlink()
    with pytest.raises(DataError, match=r"data/chunk-000/file-000\.parquet is missing"):
        import_lerobot(root, out)
    root = _broken(exported, tmp_path, "corrupt")
    (root / "data/chunk-000/file-000.parquet").write_bytes(b"not parquet")
    with pytest.raises(DataError, match=r"file-000\.parquet is not a readable parquet"):
        import_lerobot(root, out)
    root = _broken(exported, tmp_path, "noepisodes")
    shutil.rmtree(root / "meta/episodes")
    with pytest.raises(DataError, match=r"meta/episodes"):
        import_lerobot(root, out)
    root = _broken(exported, tmp_path, "novideo")
    shutil.rmtree(root / "videos")
    with pytest.raises(DataError, match=r"video file .*file-000\.mp4 is missing"):
        import_lerobot(root, out)
    root = _broken(exported, tmp_path, "shape")
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [12]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DataError, match=r"observation\.state.*shape \[12\]"):
        import_lerobot(root, out)
    root = _broken(exported, tmp_path, "action6")
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["action"]["shape"] = [6]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DataError, match=r"info\.json: action shape \[6\]"):
        import_lerobot(root, out)
    root = _broken(exported, tmp_path, "range")
    epath = root / "meta/episodes/chunk-000/file-000.parquet"
    e = pq.read_table(epath)
    key = "videos/observation.images.image/from_timestamp"
    i = e.column_names.index(key)
    e = e.set_column(i, key, pa.array([0.0, 1.8, 40.0]))
    key = "videos/observation.images.image/to_timestamp"
    e = e.set_column(e.column_names.index(key), key, pa.array([1.8, 3.2, 41.0]))
    pq.write_table(e, epath)
    with pytest.raises(DataError, match=r"file-000\.mp4.*outside"):
        import_lerobot(root, out)
    assert not (out / "episodes").exists() or not any((out / "episodes").iterdir())


def test_export_refuses_bad_input(sim_episodes, tmp_path):
    with pytest.raises(DataError, match="no episodes"):
        export_lerobot([], tmp_path / "empty")
    odd = Episode(frames=np.zeros((3, 64, 48, 3), np.uint8), actions=np.zeros((2, 7)),
                  states=np.zeros((3, 13)))
    with pytest.raises(DataError, match="frame size"):
        export_lerobot([sim_episodes[2], odd], tmp_path / "odd")
    assert not (tmp_path / "odd").exists()
    export_lerobot(sim_episodes[2:], tmp_path / "one")
    with pytest.raises(DataError, match="refusing to overwrite"):
        export_lerobot(sim_episodes[2:], tmp_path / "one")


def test_the_import_benchmark_counts_every_imported_frame_over_the_import_time(tmp_path,
                                                                              monkeypatch):
    """2 episodes of 10 steps are 22 frames; with the import timed at exactly 2 s (a clock
    that ticks 2 s per reading) the rate is 11 frames/s, not merely positive."""
    ticks = iter(range(0, 1000, 2))
    monkeypatch.setattr(bench_lerobot.time, "perf_counter", lambda: float(next(ticks)))
    assert bench_lerobot.bench_import(tmp_path, episodes=2, steps=10, size=64) == 11.0


def test_info_json_cannot_reach_outside_the_dataset(exported, tmp_path):
    """Absolute paths, `..`, symlinks leading out and format-string attribute access in the
    path templates are refused by name, before any outside file is opened or its existence
    told; fps must be a number in [0.1, 1000]."""
    out = tmp_path / "out"
    secret = tmp_path / "secret" / "file-000.parquet"
    secret.parent.mkdir()
    shutil.copy2(exported / "data/chunk-000/file-000.parquet", secret)
    cases = {
        "absolute": {"data_path": str(secret)},
        "dotdot": {"data_path": "../secret/file-{file_index:03d}.parquet"},
        "absvideo": {"video_path": "/etc/{chunk_index}"},
    }
    for name, change in cases.items():
        root = _broken(exported, tmp_path, name)
        _edit_info(root, **change)
        with pytest.raises(DataError, match="outside the dataset folder"):
            import_lerobot(root, out)
    root = _broken(exported, tmp_path, "symlink")
    data = root / "data/chunk-000/file-000.parquet"
    data.unlink()
    data.symlink_to(secret)
    with pytest.raises(DataError, match="leads outside the dataset folder"):
        import_lerobot(root, out)
    for template in ("{episode_index.__class__.__mro__}", "{chunk_index[0]}", "{home}",
                     "{chunk_index!r}", "{video_key:>999999}"):
        root = _broken(exported, tmp_path, f"fmt{abs(hash(template))}")
        _edit_info(root, video_path=template)
        with pytest.raises(DataError, match="may only use"):
            import_lerobot(root, out)
    for fps in (1e-300, True, 1e6, "5", None):
        root = _broken(exported, tmp_path, f"fps{fps}")
        _edit_info(root, fps=fps if fps is not None else 0)
        with pytest.raises(DataError, match=r"fps .* must be a number in \[0\.1, 1000\]"):
            import_lerobot(root, out)
    assert not (out / "episodes").exists() or not any((out / "episodes").iterdir())


def test_an_import_is_all_or_nothing_and_can_be_retried(exported, tmp_path):
    out = tmp_path / "out"
    root = _broken(exported, tmp_path, "dupes")
    epath = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(epath)
    pq.write_table(pa.concat_tables([table, table.slice(0, 1)]), epath)
    with pytest.raises(DataError, match=r"lists episodes \[0\] more than once; nothing"):
        import_lerobot(root, out)
    root = _broken(exported, tmp_path, "lastbad")  # the last episode fails after others built
    table = pq.read_table(epath := root / "meta/episodes/chunk-000/file-000.parquet")
    lengths = table.column("length").to_pylist()
    lengths[-1] += 5
    pq.write_table(table.set_column(table.column_names.index("length"), "length",
                                    pa.array(lengths, type=table.schema.field("length").type)),
                   epath)
    with pytest.raises(DataError, match="frames, the episode index says"):
        import_lerobot(root, out)
    assert not (out / "episodes").exists() or not any((out / "episodes").iterdir())
    assert [p.name for p in out.iterdir() if p.name.startswith(".import")] == []
    written = import_lerobot(exported, out)  # the retry of a good dataset writes every episode
    assert len(written) == len(pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet"))
    with pytest.raises(DataError, match=r"\d+ of its episodes \(lerobot-000000, .*\) were "
                                        r"imported into out/episodes already; nothing"):
        import_lerobot(exported, out)


def test_a_killed_imports_staging_is_never_listed_and_is_removed_next_time(exported, tmp_path):
    """A SIGKILL mid-import leaves `.import-<pid>-*/episodes/...` behind: those episodes are not
    real ones, and the next import clears the staging of a process that is gone."""
    out = tmp_path / "datasets" / "bot"
    pid = subprocess.Popen(["true"])  # a process that has exited: its pid is gone
    pid.wait()
    staged = out / f"{imp.STAGING}{pid.pid}-deadbeef" / "episodes" / "lerobot-000000"
    staged.mkdir(parents=True)
    (staged / "meta.json").write_text("{}")
    assert list_episodes(out) == [] and list_episodes(tmp_path / "datasets") == []
    written = import_lerobot(exported, out)
    assert list_episodes(out) == written
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose header declares width x height (its pixels are never there)."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(
            ">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) \
        + chunk(b"IEND", b"")


@pytest.mark.parametrize("side", [12_000, 15_000])
def test_a_frame_larger_than_info_json_says_is_refused_before_decoding(tmp_path, side):
    """476 KB of such PNGs asked for 7 GB per episode; the header is read, the pixels never."""
    with pytest.raises(DataError, match=rf"frame 0 of 'cam' (is {side}x{side}, info.json says "
                                        r"128x128; nothing was decoded|is not a readable image: "
                                        r"DecompressionBombError)"):
        imp._decode_images([{"bytes": _png_header(side, side)}], "cam", tmp_path, None,
                           (128, 128))
    with pytest.raises(DataError, match=r"workbench reads frames of 1 to 4096 pixels a side"):
        imp._camera_hw(tmp_path, "cam", {"shape": [side, side, 3]})
    with pytest.raises(DataError, match="frame 0 of 'cam' is not a readable image"):
        imp._decode_images([{"bytes": b"\x89PNG not really"}], "cam", tmp_path, None, (8, 8))
