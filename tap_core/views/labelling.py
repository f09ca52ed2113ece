"""What the Failure labelling page shows and stores, computed: the stores it offers, its filter
choices, the onset a save records, a save and an undo under the request's identity, where the
queue stands, the labels table, the summary's numbers and what an import did, in words. The
page keeps the widgets' values in its session state; these read them from a mapping."""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from tap_core import identity, inventory
from tap_core.data.trace import Trace
from tap_core.failures import agreement, video_import
from tap_core.intake import VIDEOS_DIR
from tap_core.store import Label, LabelStore
from tap_core.taxonomy import CHOICES, Choice
from tap_core.workspace import default_db_url, resolve_in_workspace

FILTERS = ("model", "task", "scenario")  # the queue's sidebar filters, by episode column
CATEGORIES = ("execution", "semantic", "unclear")  # the button rows, in the taxonomy's order
KAPPA_NAMES = {"cohen": "Cohen's kappa", "fleiss": "Fleiss' kappa"}
# the shares table's columns: (heading, number format or None)
SHARE_COLUMNS = {"execution_share": ("execution share", "percent"),
                 "semantic_share": ("semantic share", "percent"),
                 "execution": ("execution (n)", None), "semantic": ("semantic (n)", None),
                 "unclear": ("unclear (n)", None)}


def store_urls(root: Path) -> list[str]:
    """The workspace's store first, then every other results store it holds (files that
    already hold the store's tables, checked read-only)."""
    default = default_db_url(root)
    others = [f"sqlite:///{p}" for p in inventory.results_stores(root)]
    return [default, *(u for u in others if u != default)]


def filter_options(store: LabelStore) -> dict[str, list[str]]:
    """Each filter's values among the store's failure episodes (sorted, empty ones left out)."""
    eps = pd.DataFrame(store.episodes(failures_only=True))
    return {key: sorted(v for v in eps[key].unique() if v) if not eps.empty else []
            for key in FILTERS}


def opening_status(actor: identity.Actor) -> str:
    """The queue a person opens on: a reviewer's on the disagreements, anyone else's on all."""
    reviews = identity.may(actor, "review") and not identity.may(actor, "gold")
    return "disagree" if reviews else "all"


def mark_onset(state: MutableMapping, ep_id: int) -> None:
    """Moving the frame slider marks its frame as the onset (the box can be unticked)."""
    state.pop("flash", None)
    state[f"onset:{ep_id}"] = True
    state[f"onset_declined:{ep_id}"] = False


def onset_toggled(state: MutableMapping, ep_id: int) -> None:
    """Unticking the box by hand declines the onset, even once the slider has moved. An
    unticked box from a browser that was never shown it ticked is no untick: the slider's
    rerun ticked it here while the next key's rerun was on its way with the old value (a
    drag and S at once); the tick stays."""
    if not state.get(f"onset:{ep_id}") and not state.get(f"onset_drawn:{ep_id}"):
        state[f"onset:{ep_id}"] = True
        return
    state[f"onset_declined:{ep_id}"] = not state.get(f"onset:{ep_id}")


def onset_drawn(state: MutableMapping, ep_id: int) -> None:
    """Note what the onset box was drawn as: what the browser was last shown."""
    state[f"onset_drawn:{ep_id}"] = bool(state.get(f"onset:{ep_id}"))


def onset_of(state: Mapping, ep_id: int) -> int | None:
    """The onset a save stores: the slider's frame when its box is ticked, or when the slider
    stands off its first frame and the box was not unticked by hand. A slider moved and S
    pressed at once reach the server in one rerun, where the button's callback may run before
    the slider's: the frame itself then says it moved."""
    frame = state.get(f"frame:{ep_id}")
    moved = frame not in (None, 0) and not state.get(f"onset_declined:{ep_id}")
    return frame if state.get(f"onset:{ep_id}") or moved else None


def label_role(state: Mapping, ep_id: int) -> str:
    """The role a save stores: gold, adjudicator (when their boxes are ticked) or annotator."""
    if state.get(f"gold:{ep_id}"):
        return "gold"
    return "adjudicator" if state.get(f"adjudicate:{ep_id}") else "annotator"


@dataclass
class Saved:
    """One save: what was stored, for the message and the undo."""

    choice: Choice
    onset: int | None
    role: str

    def message(self, ep_id: int) -> str:
        said = "no onset" if self.onset is None else f"onset at frame {self.onset}"
        return f"Saved {self.choice.title[2:]} for episode {ep_id} ({said})."


def save_label(store: LabelStore, actor: identity.Actor, ep_id: int, state: Mapping) -> Saved:
    """Store the label the page's controls show for `ep_id`, under `actor`'s identity and in
    the role its boxes name (refused, PermissionRefused, when the actor may not)."""
    saved = Saved(CHOICES[state[f"choice:{ep_id}"]], onset_of(state, ep_id),
                  label_role(state, ep_id))
    identity.require(actor, identity.LABEL_ACTIONS[saved.role], annotator=actor.name)
    store.add_label(ep_id, actor.name, saved.choice.category, saved.choice.subtype,
                    onset_frame=saved.onset, note=state.get(f"note:{ep_id}", ""),
                    confidence=state.get(f"conf:{ep_id}", 1.0), role=saved.role,
                    suggestion_shown=bool(state.get(f"sugg_shown:{ep_id}")),
                    person_role=actor.role)
    return saved


def undo_last(store: LabelStore, actor: identity.Actor, ep_id: int, name: str,
              role: str) -> str:
    """Revert one save of `name` in `role`; what the episode now has, in words."""
    identity.require(actor, "label", annotator=name)
    now = store.undo(ep_id, name, role, person_role=actor.role)
    shown = f"{now.category}/{now.subtype or ''}" if now else "no label"
    return f"Undone: episode {ep_id} now has {shown} from {name}."


def queue_place(ids: Sequence[int], current: int | None) -> tuple[int, int, int | None]:
    """(episode shown, its position, the next one or None) in the queue `ids`: the current
    episode while it is queued, else the first after it, else the first."""
    if current not in ids:
        current = next((i for i in ids if current is not None and i > current), ids[0])
    pos = list(ids).index(current)
    return current, pos, ids[pos + 1] if pos + 1 < len(ids) else None


def frame_total(trace: Trace | None, video_frames: int) -> int:
    """How many frames the onset slider spans: the trace's steps and one, else the video's."""
    return trace.num_steps + 1 if trace else video_frames


def shown_onset(visible: Sequence[Label]) -> int | None:
    """The onset the replay's overlay draws: the latest visible label's that has one."""
    return next((lab.onset_frame for lab in reversed(visible) if lab.onset_frame is not None),
                None)


def labels_table(current: Sequence[Label]) -> pd.DataFrame:
    """The labels an episode has (latest per annotator), as the page lists them."""
    return pd.DataFrame([{"annotator": lab.annotator, "role": lab.role,
                          "onset": lab.onset_frame,
                          "label": f"{lab.category}/{lab.subtype or ''}", "note": lab.note}
                         for lab in current])


def choice_rows() -> list[tuple[str, list[tuple[int, Choice]]]]:
    """The taxonomy's buttons: per category, (index in CHOICES, choice) in its fixed order."""
    return [(category, [(i, c) for i, c in enumerate(CHOICES) if c.category == category])
            for category in CATEGORIES]


@dataclass
class Summary:
    """The Summary tab's numbers."""

    shares: pd.DataFrame  # execution / semantic shares per model and scenario
    annotators: agreement.Agreement  # between annotators
    suggestion: agreement.Agreement  # the suggestion against the humans
    disagreements: pd.DataFrame
    quality: pd.DataFrame  # accuracy on gold and kappa against the others, per annotator

    def metrics(self) -> list[tuple[str, str | int, str | None]]:
        """(label, value, what it was measured on) of the tab's three numbers: the annotators'
        kappa, the suggestion's against the humans, the disagreements to adjudicate."""
        inter, sugg = self.annotators, self.suggestion
        method = KAPPA_NAMES.get(inter.method or "", "kappa")
        return [(f"Annotators ({method})", _kappa(inter.kappa),
                 inter.reason or f"{inter.n_episodes} episodes"),
                ("Suggestion vs human (Cohen's kappa)", _kappa(sugg.kappa),
                 sugg.reason or f"{sugg.n_episodes} episodes"),
                ("Disagreements to adjudicate", len(self.disagreements), None)]


def _kappa(kappa: float | None) -> str:
    return "n/a" if kappa is None else f"{kappa:.2f}"


def summary(store: LabelStore, actor: identity.Actor) -> Summary | None:
    """The summary of the store's labels a person sees (a reviewer everyone's annotator
    quality, an annotator their own); None before the first label."""
    table = agreement.current_table(store)
    if table.empty:
        return None
    quality = agreement.annotator_quality(table)
    if not identity.may(actor, "review"):
        quality = quality[quality.annotator == actor.name]
    return Summary(agreement.shares(agreement.reference_labels(table)),
                   agreement.agreement(table), agreement.suggestion_agreement(store),
                   agreement.disagreements(table), quality)


def upload_format(name: str) -> str:
    """The format of an uploaded label file, by its name: 'csv' or 'json'."""
    return "csv" if name.lower().endswith(".csv") else "json"


def merge_text(rep) -> str:
    """What merging a label file did, in words."""
    return (f"Episodes: {rep.episodes_added} added, {rep.episodes_matched} matched. "
            f"Labels: {rep.labels_added} added, {rep.labels_skipped} already present.")


def import_text(rep) -> tuple[str, str]:
    """(message kind, text) of a video-folder import: a warning listing what was skipped."""
    text = f"{len(rep.imported)} videos imported."
    if rep.skipped:
        text += " Skipped:\n" + "\n".join(f"- `{n}`: {r}" for n, r in rep.skipped)
    return ("warning" if rep.skipped else "success"), text


def import_video_folder(store: LabelStore, folder: str, meta: str, root: Path):
    """Import a workspace folder of MP4 failure videos (with an optional metadata CSV, column
    'file'), their copies under `imported_videos/`; refused for a path outside the workspace."""
    return video_import.import_videos(store, resolve_in_workspace(folder), Path(root) / VIDEOS_DIR,
                                  resolve_in_workspace(meta) if meta else None, media_root=root)
