"""Attention figures: the grid in PNG (300 dpi) / PDF / SVG, the region-mass chart, the
H.264 attention video, the Rerun recording and `tap figures attention`."""

from __future__ import annotations

import io

import imageio.v2 as imageio
import numpy as np
import pytest
import torch
from PIL import Image

from tap_core import checkpoint
from tap_core.attention.figures import (
    attention_grid,
    attention_video,
    episode_maps,
    grid_rows,
    region_mass_figure,
    rerun_recording,
)
from tap_core.attention.regions import measure_episode, summarize_masses
from tap_core.cli import main
from tap_core.data.episode import write_episode
from tap_core.errors import AnalysisError
from tap_core.model import TapPolicy, Vocabulary
from tap_core.plotting import figure_bytes, overlay
from tests.attention.test_gradcam import (
    BOTTOM_LEFT,
    INSTRUCTION,
    SMALL,
    TOP_RIGHT,
    make_episode,
    region_policy,
)


@pytest.fixture(scope="module")
def models():
    return {"Stage 1": region_policy(TOP_RIGHT, stage="inverse_dynamics"),
            "Stage 2": region_policy(BOTTOM_LEFT, seed=1, stage="behavior_cloning")}


def test_grid_exports_png_at_300_dpi_pdf_and_svg(models) -> None:
    rows = grid_rows(models, [("ep", make_episode(4))], [0, 3])
    assert [r.label for r in rows] == ["ep t=0", "ep t=3"]
    fig = attention_grid(rows, list(models), "shared")
    png = figure_bytes(fig, "png")
    image = Image.open(io.BytesIO(png))
    assert image.info["dpi"] == pytest.approx((300, 300), abs=0.5)
    assert image.size[0] > 3 * 300  # three columns of about 1.6 inches
    assert figure_bytes(fig, "pdf").startswith(b"%PDF")
    assert b"<svg" in figure_bytes(fig, "svg")[:500]
    with pytest.raises(AnalysisError, match="unknown figure format 'jpg'"):
        figure_bytes(fig, "jpg")
    with pytest.raises(AnalysisError, match="one map per model"):
        attention_grid(rows, ["only one"])
    edited = attention_grid(rows, list(models), "shared", instruction="put the spoon down")
    assert 'Instruction: "put the spoon down"' in edited._supxlabel.get_text()
    assert "Instruction" not in fig._supxlabel.get_text()


def test_overlay_keeps_unattended_pixels_and_checks_shape() -> None:
    frame = np.full((8, 8, 3), 100, np.uint8)
    cam = np.zeros((8, 8), np.float32)
    cam[0, 0] = 1.0
    out = overlay(frame, cam)
    assert out.shape == frame.shape and out.dtype == np.uint8
    assert (out[1:, 1:] == 100).all() and (out[0, 0] != 100).any()
    with pytest.raises(AnalysisError, match="does not match"):
        overlay(frame, cam[:4])


def test_region_mass_chart(models) -> None:
    records, segs = measure_episode(models, make_episode(3), "ep")
    summary = summarize_masses(records, [segs], n_boot=100)
    fig = region_mass_figure(summary)
    assert figure_bytes(fig, "png", dpi=80).startswith(b"\x89PNG")
    # right: each bar is its model's mean share of that category
    lift_ax, share_ax = fig.axes
    drawn = sorted(round(p.get_height(), 6) for p in share_ax.patches if p.get_height() > 0)
    assert drawn == sorted(round(v, 6) for v in summary["share"] if v > 0)
    # left: each model's dots are its gripper and target shares over their chance
    claim = summary[summary.category.isin(["gripper", "target"])]
    dots = sorted(round(float(y), 6) for line in lift_ax.lines
                  for y in line.get_ydata() if line.get_marker() == "o")
    assert dots == sorted(round(r.share / r.chance, 6) for r in claim.itertuples())
    assert lift_ax.get_yscale() == "log"
    with pytest.raises(AnalysisError, match="no region masses"):
        region_mass_figure(summary.iloc[0:0])


def test_attention_video_is_h264_with_one_frame_per_step(models, tmp_path) -> None:
    ep = make_episode(5)
    maps = episode_maps(models, ep)
    assert {k: v.shape for k, v in maps.items()} == {k: (5, 64, 64) for k in models}
    data = attention_video(ep.frames, maps, fps=5.0, scale=2)
    path = tmp_path / "a.mp4"
    path.write_bytes(data)
    reader = imageio.get_reader(path)
    meta = reader.get_meta_data()
    frames = [f for f in reader]
    reader.close()
    assert meta["codec"] == "h264"
    assert len(frames) == 5
    assert frames[0].shape == (128, 3 * 128, 3)  # frame | Stage 1 | Stage 2, scaled x2


def test_rerun_recording_holds_frames_maps_actions_and_ee_pose(models) -> None:
    ep = make_episode(3)
    data = rerun_recording(ep, episode_maps(models, ep))
    assert data.startswith(b"RRF2")
    for entity in (b"camera/frame", b"attention/stage_1", b"attention/stage_2", b"action/dz",
                   b"world/ee", b"region_mass/stage_1/gripper"):
        assert entity in data


def plain_policy(stage: str, seed: int) -> TapPolicy:
    """A small policy that fits its config (a checkpoint holds only the TAP architecture)."""
    torch.manual_seed(seed)
    policy = TapPolicy(SMALL, Vocabulary(Vocabulary.split(INSTRUCTION)))
    policy.stage = stage
    return policy


def test_cli_figures_attention(tmp_path, capsys) -> None:
    paths = {name: checkpoint.save(plain_policy(stage, i), tmp_path / "ckpt" / name)
             for i, (name, stage) in enumerate([("Stage 1", "inverse_dynamics"),
                                                 ("Stage 2", "behavior_cloning")])}
    data = tmp_path / "data"
    write_episode(data, make_episode(4, seed=0), "ep0")
    write_episode(data, make_episode(4, seed=1), "ep1")
    out = tmp_path / "fig" / "attention.pdf"
    argv = ["figures", "attention", "--stage1", str(paths["Stage 1"]), "--stage2",
            str(paths["Stage 2"]), "--episodes", str(data), "--frames", "0", "2",
            "--out", str(out), "--video", str(tmp_path / "a.mp4"), "--rrd", str(tmp_path / "a.rrd")]
    assert main(argv) == 0
    assert out.read_bytes().startswith(b"%PDF")
    assert "4 rows x 3 columns" in capsys.readouterr().out
    assert (tmp_path / "a.mp4").stat().st_size > 0 and (tmp_path / "a.rrd").stat().st_size > 0
    bad = argv[:-4]
    bad[bad.index("--out") + 1] = str(tmp_path / "fig.gif")
    assert main(bad) == 2
    assert "unknown figure format 'gif'" in capsys.readouterr().err
    no_text = tmp_path / "bare"
    write_episode(no_text, make_episode(2, instruction=""), "ep")
    bad = argv[:-4]
    bad[bad.index("--episodes") + 1] = str(no_text)
    bad[bad.index("--frames") + 1: bad.index("--frames") + 3] = ["0", "1"]
    assert main(bad) == 2
    assert "empty instruction" in capsys.readouterr().err
