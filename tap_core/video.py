"""H.264 MP4 writing and reading (browsers play only H.264 in MP4)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import imageio.v2 as imageio
import numpy as np

from tap_core.errors import DataError


def write_mp4(path: str | os.PathLike, frames: np.ndarray, fps: float = 5.0,
              preset: str = "medium") -> Path:
    """Write uint8 frames (T, H, W, 3) as H.264 / yuv420p MP4, atomically. `preset` is x264's
    speed / size trade-off (a replay rendered while a labeller waits takes "veryfast")."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
        raise DataError(f"video frames must be (T, H, W, 3), got {frames.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.mp4")
    # even sides are required by yuv420p; macro_block_size=2 keeps the size otherwise
    h, w = frames.shape[1] - frames.shape[1] % 2, frames.shape[2] - frames.shape[2] % 2
    with imageio.get_writer(tmp, fps=fps, codec="libx264", pixelformat="yuv420p",
                            macro_block_size=2, ffmpeg_log_level="error",
                            output_params=["-preset", preset]) as writer:
        for frame in frames[:, :h, :w]:
            writer.append_data(np.ascontiguousarray(frame.astype(np.uint8)))
    os.replace(tmp, path)
    return path


def mp4_bytes(frames: np.ndarray, fps: float = 5.0) -> bytes:
    """The H.264 MP4 of `frames` as bytes (for st.video and download buttons)."""
    with tempfile.TemporaryDirectory() as tmp:
        return write_mp4(Path(tmp) / "video.mp4", frames, fps=fps).read_bytes()


def read_mp4(path: str | os.PathLike) -> np.ndarray:
    """All frames (T, H, W, 3) uint8 of a video file."""
    try:
        with imageio.get_reader(path) as reader:
            return np.stack([np.asarray(f) for f in reader])
    except (OSError, RuntimeError, ValueError) as err:
        raise DataError(f"cannot read video {path}: {err}") from err
