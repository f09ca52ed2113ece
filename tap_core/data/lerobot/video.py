"""Camera videos of a LeRobot dataset, with PyAV (imported at call time).

Exports are AV1 (libsvtav1, as LeRobot writes by default) when PyAV has that encoder, else
H.264 (libx264), yuv420p, a keyframe every `gop` frames, single-threaded encoders: the same
episodes give the same bytes. Frames of each episode are placed at
pts = (frame offset in the file) / fps, so LeRobot's `from_timestamp + timestamp` lookup hits
them exactly. Import decodes H.264, AV1 (libdav1d) or anything else FFmpeg reads, by timestamp
range.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np

from tap_core.data.lerobot.format import VIDEO_PATH
from tap_core.errors import ConfigError, DataError

# encoder name -> (codec options); single-threaded for byte-identical outputs
CODEC_OPTIONS = {
    "libsvtav1": {"crf": "30", "preset": "8", "svtav1-params": "lp=1"},
    "libaom-av1": {"crf": "30", "cpu-used": "8", "row-mt": "0", "threads": "1"},
    "libx264": {"crf": "18", "preset": "medium", "bf": "0", "threads": "1"},
}
CODEC_ALIASES = {"h264": "libx264", "av1": "libsvtav1", "svtav1": "libsvtav1", "aom": "libaom-av1"}


def available_video_codecs() -> list[str]:
    """The export encoders PyAV offers here, in order of preference (AV1 first)."""

    have = set(av.codecs_available)
    return [c for c in ("libsvtav1", "libaom-av1", "libx264") if c in have]


def default_video_codec() -> str:
    """AV1 (libsvtav1, LeRobot's default) where PyAV has an AV1 encoder, else H.264."""
    codecs = available_video_codecs()
    if not codecs:
        raise ConfigError("PyAV offers neither an AV1 encoder nor libx264")
    return codecs[0]


def resolve_codec(codec: str | None) -> str:
    """The encoder `codec` names ("auto", an alias or an encoder), checked to be available."""
    if codec in (None, "auto"):
        return default_video_codec()
    name = CODEC_ALIASES.get(codec, codec)
    if name not in CODEC_OPTIONS:
        raise ConfigError(f"codec={codec!r} is not supported; use one of "
                          f"{sorted(CODEC_OPTIONS) + sorted(CODEC_ALIASES)} or 'auto'")
    if name not in available_video_codecs():
        raise ConfigError(f"codec {name!r} is not available in this PyAV build; "
                          f"available: {available_video_codecs()}")
    return name


class VideoWriter:
    """Episodes of one camera appended to MP4 files that roll over at a size limit."""

    def __init__(self, root: Path, key: str, fps: int, size: tuple[int, int], codec: str,
                 gop: int, limit_mb: float):
        self.root, self.key, self.fps, self.codec, self.gop = root, key, fps, codec, gop
        self.h, self.w = size
        self.limit_bytes = limit_mb * 1024 * 1024
        self.file_index = self.frames_in_file = self.bytes_in_file = 0
        self.container = self.stream = None
        self.path: Path | None = None

    def _open(self) -> None:

        self.path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=0,
                                                  file_index=self.file_index)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(self.path), "w", options={"fflags": "+bitexact"})
        opts = {**CODEC_OPTIONS[self.codec], "g": str(self.gop)}
        self.stream = self.container.add_stream(self.codec, rate=self.fps, options=opts)
        self.stream.width, self.stream.height, self.stream.pix_fmt = self.w, self.h, "yuv420p"
        self.stream.time_base = Fraction(1, self.fps)
        self.stream.codec_context.options = {**opts, "flags": "+bitexact"}
        self.frames_in_file = self.bytes_in_file = 0

    def _close(self) -> None:
        if self.container is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
            self.container = self.stream = None

    def add_episode(self, frames: np.ndarray) -> dict[str, Any]:
        """Append an episode; returns its chunk/file index and from/to timestamps."""

        if self.container is not None and self.bytes_in_file >= self.limit_bytes:
            self._close()
            self.file_index += 1
        if self.container is None:
            self._open()
        start = self.frames_in_file
        for frame in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            # one swscale thread: slice threads alive when another thread forks deadlock the child
            vf = vf.reformat(format="yuv420p", threads=1)
            vf.pts = self.frames_in_file
            self.frames_in_file += 1
            for packet in self.stream.encode(vf):
                self.bytes_in_file += packet.size
                self.container.mux(packet)
        p = f"videos/{self.key}/"
        return {p + "chunk_index": 0, p + "file_index": self.file_index,
                p + "from_timestamp": start / self.fps,
                p + "to_timestamp": self.frames_in_file / self.fps}

    def close(self) -> None:
        self._close()


def video_info(path: Path, codec: str, gop: int) -> dict[str, Any]:
    """The `info` of a video feature in info.json, read from the written file."""

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        info = {"video.height": s.height, "video.width": s.width,
                "video.codec": s.codec.canonical_name,
                "video.pix_fmt": s.pix_fmt, "video.fps": int(s.base_rate),
                "video.channels": 3, "has_audio": False}
    opts = CODEC_OPTIONS[codec]
    info.update({"video.g": gop, "video.crf": int(opts["crf"]),
                 "video.preset": opts.get("preset"), "video.fast_decode": 0,
                 "is_depth_map": False})
    return info


class VideoReader:
    """Decode frames by timestamp from MP4 files, keeping the last container open."""

    def __init__(self, size: tuple[int, int] | None):
        self.size = size  # (height, width) or None
        self._path: Path | None = None
        self._container = None

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
            self._container = None

    def frames(self, path: Path, timestamps: np.ndarray, tolerance: float) -> np.ndarray:
        """The frames nearest `timestamps` (seconds), each within `tolerance`."""
        stream = self._open(path)
        got_ts, got = self._decode(path, stream, float(timestamps.min()),
                                   float(timestamps.max()), tolerance)
        got_arr = np.asarray(got_ts)
        out: list[np.ndarray] = [None] * len(timestamps)  # type: ignore[list-item]
        order = np.argsort(timestamps, kind="stable")
        for j, ts in zip(order, np.sort(timestamps), strict=True):
            k = int(np.argmin(np.abs(got_arr - ts)))
            if abs(got_arr[k] - ts) > tolerance:
                raise DataError(f"{path}: no frame at {ts:.4f} s (nearest {got_arr[k]:.4f} s, "
                                f"tolerance {tolerance:.4f} s): the episode's timestamps lie "
                                "outside the video's range")
            out[j] = got[k]
        return np.stack(out)

    def _open(self, path: Path):

        if not path.is_file():
            raise DataError(f"video file {path} is missing")
        if self._path != path:
            self.close()
            try:
                self._container = av.open(str(path))
            except (av.error.FFmpegError, OSError) as err:
                raise DataError(f"cannot open video {path}: {err}") from err
            self._path = path
        if not self._container.streams.video:
            raise DataError(f"{path} has no video stream")
        return self._container.streams.video[0]

    def _decode(self, path: Path, stream, first: float, last: float,
                tolerance: float) -> tuple[list[float], list[np.ndarray]]:
        """The decoded frames from `first` to `last` seconds (within `tolerance`), with their
        timestamps."""

        c = self._container
        got_ts: list[float] = []
        got: list[np.ndarray] = []
        size = {} if self.size is None else {"width": self.size[1], "height": self.size[0]}
        try:
            c.seek(max(0, int(first / stream.time_base) - 1), backward=True, any_frame=False,
                   stream=stream)
            for frame in c.decode(stream):
                if frame.pts is None:
                    continue
                ts = float(frame.pts * stream.time_base)
                if ts < first - tolerance:
                    continue
                rgb = frame.reformat(format="rgb24", interpolation="AREA", threads=1, **size)
                got.append(rgb.to_ndarray())  # threads=1: see VideoWriter.add_episode
                got_ts.append(ts)
                if ts >= last - tolerance:
                    break
        except av.error.FFmpegError as err:
            raise DataError(f"cannot decode {path}: {err}") from err
        if not got:
            raise DataError(f"{path}: no frame near timestamps {first:.4f}..{last:.4f} s "
                            "(the episode lies outside the video)")
        return got_ts, got
