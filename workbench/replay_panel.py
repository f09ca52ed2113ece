"""A reusable Streamlit panel that shows a stored episode as a replay: a size picker, the policy
camera and the close-up side by side, overlay toggles, progress while it renders in the
background, the stored video (with a warning) when the replay refuses, and the 3D Rerun
recording as a download.

All logic lives in `tap_core.evaluation.replay`; this module only lays it out."""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import TimeoutError as FutureTimeout
from functools import partial
from pathlib import Path
from typing import Any

import streamlit as st

from tap_core.errors import TapError
from tap_core.evaluation.replay import (
    CLOSEUP,
    DEFAULT_SIZE,
    POLICY_CAMERA,
    NotReplayable,
    Render,
    ReplayError,
    episode_roots,
    recording_file,
    render_in_background,
    replay_notes,
    replay_videos,
)
from tap_core.failures.queue import resolve_media
from tap_core.failures.video_import import probe_video
from tap_core.plotting import figure_bytes
from tap_core.sim.overlays import Overlays
from tap_core.views.forecast import episode_forecast, forecast_caption, forecast_figure
from workbench.ui import shows_errors

SIZES = (256, 384, 512, 640, 768)
CAMERA_TITLES = {POLICY_CAMERA: "policy camera", CLOSEUP: "close-up (gripper and target)"}
# (overlay, short label that fits its column at 1400 px, what it draws, on by default)
TOGGLES = (("arrow", "arrow", "the commanded translation, from the gripper", True),
           ("gripper", "gripper", "the gripper command: open or close", True),
           ("outline", "outline", "the target object's outline", False),
           ("onset", "onset", "the labelled failure onset", True))


def replay_controls(key: str) -> tuple[int, Overlays]:
    """Size picker and overlay toggles; returns the size and the overlays chosen."""
    cols = st.columns([2, 1, 1, 1, 1])
    size = cols[0].select_slider("Replay size (px)", SIZES, value=DEFAULT_SIZE,
                                 key=f"{key}:size")
    on = {name: col.toggle(label, value=default, key=f"{key}:{name}", help=what)
          for col, (name, label, what, default) in zip(cols[1:], TOGGLES, strict=True)}
    return int(size), Overlays(**on)


WAIT_S = 1.0  # a render that finishes within this shows in the same script run


def replay_media(store: Any, episode: dict, *, key: str, size: int, overlays: Overlays,
                 onset_frame: int | None, stacked: bool = False,
                 background: bool = True) -> bool:
    """Both cameras' replay videos (rendered on first open, with progress, cached after); the
    stored video when the episode cannot be replayed. Returns whether it replayed. With
    `background` the render runs in a thread and this script run ends meanwhile, so the page's
    other controls (the labelling keys) keep working; without it the run waits, rendering in
    this thread (a page that also renders its live scene in this thread keeps EGL to one)."""
    try:
        if background:
            job = render_in_background(episode, episode_roots(store), size, overlays,
                                       onset_frame)
            paths = job.future.result(timeout=WAIT_S)
        else:
            paths = _render_here(store, episode, size, overlays, onset_frame)
    except FutureTimeout:
        _rendering(job, size)
        return False
    except NotReplayable as err:
        if episode.get("source") == "import":
            st.info(f"{err}.")
        else:
            st.warning(f"No replay: {err}. Showing the stored 128 px video.")
        return _stored_video(store, episode, key)
    except ReplayError as err:
        st.warning(f"The replay refused: {err}. Showing the stored 128 px video instead.")
        return _stored_video(store, episode, key)
    except TapError as err:
        st.error(str(err))
        return False
    st.session_state[f"{key}:shown"] = {cam: str(p) for cam, p in paths.items()}
    places = [st.container() for _ in paths] if stacked else st.columns(len(paths))
    for place, (cam, path) in zip(places, paths.items(), strict=True):
        place.video(path.read_bytes(), format="video/mp4")
        place.caption(f"{CAMERA_TITLES.get(cam, cam)} · {size}x{size}")
    notes, warnings = replay_notes(episode, size)
    for warning in warnings:
        st.warning(warning)
    if notes:
        st.caption(" ".join(notes))
    return True


def _render_here(store: Any, episode: dict, size: int, overlays: Overlays,
                 onset_frame: int | None) -> dict:
    bar = st.empty()

    def progress(done: int, total: int) -> None:
        bar.progress(done / max(1, total), text=f"Replaying step {done}/{total} at {size} px")

    try:
        return replay_videos(episode, episode_roots(store), size, overlays, onset_frame,
                             progress=progress)
    finally:
        bar.empty()


@st.fragment(run_every=0.5)
def _rendering(job: Render, size: int) -> None:
    """Progress of a background render, polled; the page reruns once it is done."""
    if job.future.done():
        st.rerun(scope="app")
    st.progress(job.done / max(1, job.total),
                text=f"Replaying step {job.done}/{job.total or '?'} at {size} px (in the "
                     "background: the page's keys and controls work meanwhile)")


def _stored_video(store: Any, episode: dict, key: str, native: bool = False) -> bool:
    video = None
    with shows_errors("Video not shown: ", st.warning):  # a media path out of the workspace
        video = resolve_media(store, episode.get("video"))
    st.session_state[f"{key}:shown"] = {"stored": str(video) if video else None}
    if video is None:
        st.info(f"No stored video for this episode ({episode.get('video') or 'none stored'}).")
    elif native:  # a real robot's video: its own pixels, not stretched to the column
        meta, _ = probe_video(video)
        width, height = (meta or {}).get("size") or (None, None)
        st.video(video.read_bytes(), format="video/mp4", width=int(width) if width else
                 "stretch")
        st.caption("imported video, no simulator behind it: shown at its native resolution"
                   + (f" ({width}x{height})" if width else ""))
    else:
        st.video(video.read_bytes(), format="video/mp4")
    return False


def recording_download(store: Any, named: Sequence[tuple[str, dict]], *, key: str,
                       size: int) -> None:
    """The 3D replay (.rrd) as a download, with the command that opens it."""
    name = "replay-" + "-".join(str(ep.get("id", "x")) for _, ep in named) + ".rrd"
    st.download_button("3D replay (.rrd)", data=partial(_recording, store, tuple(named), size),
                       file_name=name, mime="application/octet-stream", on_click="ignore",
                       icon=":material/view_in_ar:", key=f"{key}:rrd")
    st.caption(f"Open it with `rerun {name}` (objects as boxes, the gripper path coloured by "
               "open / closed, both cameras on one timeline).")


def _recording(store: Any, named: tuple, size: int) -> bytes:
    return Path(recording_file(list(named), episode_roots(store), size)).read_bytes()


def replay_panel(store: Any, episode: dict, *, key: str, onset_frame: int | None) -> None:
    """The replay of one stored episode with its controls and the .rrd download. The size and
    overlays are one choice for every episode of the page (keyed by `key` before its ':'). An
    imported video has no simulator behind it: it is shown at its native size, without them."""
    if episode.get("source") == "import":
        _stored_video(store, episode, key, native=True)
        return
    size, overlays = replay_controls(key.split(":")[0])
    if replay_media(store, episode, key=key, size=size, overlays=overlays,
                    onset_frame=onset_frame):
        recording_download(store, [(episode.get("model") or "run", episode)], key=key,
                           size=size)


@st.cache_data(show_spinner=False, max_entries=64)
def _forecast_png(uid: str, model: str, onset: int | None, onset_label: str) -> bytes:
    fc = episode_forecast({"uid": uid, "model": model})
    return figure_bytes(forecast_figure(fc, onset, onset_label), "png", dpi=110)


def forecast_panel(episode: dict, onset: int | None, onset_label: str = "") -> None:
    """The episode's failure forecast under its replay (the fixture detector's score over
    time, its conformal thresholds, the alarms and the onset), or in one line why none."""
    with shows_errors("Forecast not shown: ", st.caption) as shown:
        fc = episode_forecast(episode)
    if shown.failed:
        return
    if isinstance(fc, str):
        st.caption(fc)
        return
    st.image(_forecast_png(str(episode.get("uid")), str(episode.get("model")), onset,
                           onset_label))
    st.caption(forecast_caption(fc, onset, onset_label))
