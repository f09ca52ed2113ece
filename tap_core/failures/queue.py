"""The labelling page's logic, kept out of Streamlit: the queue of failure episodes with its
filters, where an episode's video and trace live, single video frames, and the trace plot used
to mark the onset of a failure."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np
import pandas as pd
import sqlalchemy as sa
from matplotlib.figure import Figure

from tap_core.data.trace import Trace
from tap_core.errors import AnalysisError, DataError
from tap_core.failures.agreement import current_table, disagreements
from tap_core.store import Label, LabelStore
from tap_core.taxonomy import CHOICES
from tap_core.workspace import workspace_dir

STATUSES = ("all", "unlabelled", "labelled", "disagree")
GOLD_EVERY = 5  # one gold episode in each five of an annotator's queue, while gold ones last


@dataclass
class QueueFilter:
    """Which failure episodes the queue shows."""

    model: str = ""  # "" = any
    task: str = ""
    scenario: str = ""
    status: str = "all"  # all | unlabelled (by this annotator) | labelled | disagree
    annotator: str = ""  # whose labels "unlabelled" refers to ("" = anyone's)
    mix_gold: bool = False  # gold episodes every GOLD_EVERY-th, unmarked (an annotator's queue)

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise AnalysisError(f"queue status {self.status!r} is not one of {', '.join(STATUSES)}")


def failure_queue(store: LabelStore, flt: QueueFilter | None = None) -> pd.DataFrame:
    """Failed (or outcome-unknown) episodes in id order, with how many annotators labelled each."""
    flt = flt or QueueFilter()
    eps = pd.DataFrame(store.episodes(failures_only=True))
    cols = ["id", "model", "task", "scenario", "seed", "trial", "source", "video", "labels"]
    if eps.empty:
        return pd.DataFrame(columns=cols)
    table = current_table(store)
    ann = table[table.role == "annotator"]
    eps["labels"] = eps.id.map(ann.groupby("episode_id").annotator.nunique()).fillna(0).astype(int)
    for key in ("model", "task", "scenario"):
        if getattr(flt, key):
            eps = eps[eps[key] == getattr(flt, key)]
    if flt.status == "unlabelled":
        done = (
            set(ann[ann.annotator == flt.annotator].episode_id)
            if flt.annotator
            else set(ann.episode_id)
        )
        eps = eps[~eps.id.isin(done)]
    elif flt.status == "labelled":
        eps = eps[eps.labels > 0]
    elif flt.status == "disagree":
        eps = eps[eps.id.isin(set(disagreements(table).episode_id))]
    if flt.mix_gold:
        eps = mix_gold(eps, set(table[table.role == "gold"].episode_id))
    return eps[cols].reset_index(drop=True)


def mix_gold(eps: pd.DataFrame, gold_ids: set[int], every: int = GOLD_EVERY) -> pd.DataFrame:
    """The queue with its gold episodes at every `every`-th place (each order kept), so that
    an annotator meets them at a set rate; nothing marks them."""
    is_gold = eps.id.isin(gold_ids)
    gold, rest = list(eps.index[is_gold]), list(eps.index[~is_gold])
    order: list[int] = []
    while gold or rest:
        take_gold = gold and (not rest or (len(order) + 1) % every == 0)
        order.append(gold.pop(0) if take_gold else rest.pop(0))
    return eps.loc[order]


def visible_labels(current: list[Label], viewer: str | None, blind: bool,
                   sees_gold: bool) -> list[Label]:
    """The current labels one viewer may see (the table and the onset overlay): a gold answer
    only to whoever may fix gold; while blind, only the viewer's own, so that agreement is
    measured between labels that did not see each other."""
    shown = [lab for lab in current if sees_gold or lab.role != "gold"]
    return [lab for lab in shown if lab.annotator == viewer] if blind else shown


def preselect(current: list[Label], annotator: str) -> int | None:
    """Index into CHOICES to pre-select: the annotator's own current label, else nothing. A
    machine's suggestion is shown beside the choices, never pre-selected: a label a person
    saves is the person's."""
    mine = [lab for lab in current if lab.annotator == annotator and lab.role == "annotator"]
    if not mine:
        return None
    return _choice(mine[-1].category, mine[-1].subtype)


def suggestion_choice(suggestion: dict[str, Any]) -> int | None:
    """Index into CHOICES of an automatic suggestion (for its "apply" key), None when the
    taxonomy has no such choice."""
    return _choice(suggestion.get("category"), suggestion.get("subtype"))


def _choice(category: str | None, subtype: str | None) -> int | None:
    return next((i for i, c in enumerate(CHOICES) if (c.category, c.subtype) == (category,
                                                                                  subtype)), None)


def media_roots(store: LabelStore) -> list[Path]:
    """Folders relative media paths are resolved against: the database's folder, then the
    workspace."""
    return url_roots(store.url)


def url_roots(store_url: str) -> list[Path]:
    """media_roots of the store at `store_url`."""
    roots = []
    url = sa.make_url(store_url)
    if url.get_backend_name() == "sqlite" and url.database and url.database != ":memory:":
        roots.append(Path(url.database).resolve().parent)
    roots.append(workspace_dir())
    return roots


def resolve_media(store: LabelStore, rel: str | None) -> Path | None:
    """The file a stored video/trace path points to, or None when it is missing. A path that
    resolves outside the media roots (absolute, `..`, or a symlink leading out) is refused
    with DataError: the page would otherwise send any local file to the browser."""
    if not rel:
        return None
    roots = [root.resolve() for root in media_roots(store)]
    path = Path(rel)
    candidates = [path] if path.is_absolute() else [root / path for root in roots]
    for candidate in candidates:
        real = candidate.resolve()
        if not any(real == root or root in real.parents for root in roots):
            raise DataError(f"media path {rel!r} resolves to {real}, outside the workspace "
                            f"({', '.join(map(str, roots))}); it is not shown")
        if real.is_file():
            return real
    return None


def frame_count(video: Path) -> int:
    """Number of frames of a video (decodes it once)."""
    try:
        return int(imageio_ffmpeg.count_frames_and_secs(str(video))[0])
    except (OSError, RuntimeError) as err:
        raise DataError(f"cannot read video {video.name}: {err}") from err


def read_frame(video: Path, index: int) -> np.ndarray:
    """Frame `index` of a video as (H, W, 3) uint8."""
    try:
        return np.asarray(iio.imread(video, index=int(index)))
    except (OSError, RuntimeError, IndexError, StopIteration) as err:
        raise DataError(f"cannot read frame {index} of {video.name}: {err}") from err


def trace_figure(trace: Trace, frame: int | None = None) -> Figure:
    """EE position, gripper opening/command and object heights over time, with the selected
    frame as a vertical line (the onset being marked)."""
    fig = Figure(figsize=(7.0, 4.2), layout="constrained")
    ax_ee, ax_grip, ax_obj = fig.subplots(3, 1, sharex=True)
    for i, axis in enumerate("xyz"):
        ax_ee.plot(trace.t, trace.ee_pos[:, i], label=f"EE {axis}")
    ax_ee.set_ylabel("EE (m)")
    ax_grip.plot(trace.t, trace.gripper_opening * 100, label="opening (cm)")
    ax_grip.step(trace.t[1:], trace.gripper_cmd, where="pre", label="command", alpha=0.7)
    ax_grip.set_ylabel("gripper")
    for name, pos in trace.object_pos.items():
        dist = np.linalg.norm(trace.ee_pos - pos, axis=1) * 100
        ax_obj.plot(trace.t, dist, label=f"{name} ({trace.roles[name]})")
        grasp = trace.finger_contacts.get(name)
        if grasp is not None and grasp.all(axis=1).any():
            held = grasp.all(axis=1)
            ax_obj.scatter(trace.t[held], dist[held], s=8, marker="s")
    ax_obj.set_ylabel("EE-object (cm)")
    ax_obj.set_xlabel("time (s)")
    for ax in (ax_ee, ax_grip, ax_obj):
        ax.legend(fontsize=6, loc="upper right", ncol=3)
        ax.tick_params(labelsize=7)
        if frame is not None and 0 <= frame < trace.t.shape[0]:
            ax.axvline(trace.t[frame], color="red", lw=1)
    return fig


def episode_title(ep: dict[str, Any]) -> str:
    """One line naming an episode in the queue; what an episode does not know (an imported
    one's seed, trial or scenario) is left out, not shown as '?' or 'nan'."""
    def known(key: str) -> bool:
        value = ep.get(key)
        return value is not None and value == value and value != ""  # NaN != NaN

    if ep.get("source") == "import":
        parts = ["imported", *(str(ep[k]) for k in ("model", "task") if known(k))]
    else:
        parts = [ep.get("model") or "?", ep.get("task") or "?", ep.get("scenario") or "-"]
    parts += [f"{k} {int(ep[k])}" for k in ("seed", "trial") if known(k)]
    return f"#{ep['id']} " + " / ".join(str(p) for p in parts)
