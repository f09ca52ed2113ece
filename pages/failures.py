"""Failure labelling: sort failed rollouts into execution vs semantic failures (the paper's
taxonomy), quickly, with several annotators, into the append-only label store."""

from __future__ import annotations

from pathlib import Path

import streamlit as st

from tap_core import identity
from tap_core.data.trace import load_trace
from tap_core.errors import LabelStoreError
from tap_core.failures import queue
from tap_core.plotting import figure_bytes
from tap_core.store import NOTE_MAX, LabelStore
from tap_core.taxonomy import PAPER_SHARES, describe
from tap_core.views import forecast
from tap_core.views import labelling as views
from tap_core.workspace import workspace_dir
from workbench.keys import keys_to_the_page
from workbench.labelling_panels import exchange_tab, summary_tab
from workbench.replay_panel import forecast_panel, replay_panel
from workbench.ui import gate, plural, request_actor, shows_errors

st.title("Failure labelling")
st.caption("Execution failure: right object and sub-task, failed contact. Semantic failure: "
           "smooth execution toward the wrong goal. The paper finds about "
           f"{PAPER_SHARES['execution']:.0%} / {PAPER_SHARES['semantic']:.0%}.")


@st.cache_resource(show_spinner=False)
def open_store(url: str) -> LabelStore:
    """One store (engine) per URL for the whole app."""
    return LabelStore(url)


def flash_error(text: str) -> None:
    """An error a button callback raised, shown at the top of the next run."""
    st.session_state.flash = ("error", text)


@st.cache_data(show_spinner=False, max_entries=256)
def cached_frame(path: str, mtime: float, index: int):
    """A decoded video frame (cached: the slider revisits frames)."""
    return queue.read_frame(Path(path), index)


@st.cache_data(show_spinner=False, max_entries=64)
def cached_count(path: str, mtime: float) -> int:
    """Frame count of a video."""
    return queue.frame_count(Path(path))


@st.cache_data(show_spinner=False, max_entries=256)
def cached_trace_png(path: str, mtime: float, frame: int) -> bytes:
    """The trace plot with the frame marked, as PNG (re-drawn only when the frame changes)."""
    return figure_bytes(queue.trace_figure(load_trace(path), frame), "png", dpi=110)


def choose_store() -> LabelStore:
    """The store from default_db_url(), or another results store of the workspace: only files
    that already hold the store's tables (checked read-only), so that picking one never writes
    the store's tables into a foreign database."""
    urls = views.store_urls(workspace_dir())
    return open_store(st.sidebar.selectbox("Store", urls) if len(urls) > 1 else urls[0])


def who_labels() -> identity.Actor:
    """The annotator: the deployment's identity, shown and not editable, or (local mode) a
    typed name, kept in the session and the URL so that a reload or a bookmark keeps it."""
    actor = gate()
    if actor.verified:
        st.session_state["annotator"] = actor.name
        st.sidebar.text_input("Annotator", value=actor.name, disabled=True, key="annotator_shown",
                              help=f"from the {actor.mode} login, not typed")
    else:
        st.session_state.setdefault("annotator", st.query_params.get("annotator", ""))
        name = st.sidebar.text_input("Annotator", key="annotator", placeholder="your name")
        if name.strip():
            st.query_params["annotator"] = name.strip()
        st.sidebar.caption("Local mode: names are typed here and not verified; serve a team "
                           "through a proxy (docs/security.md).")
        try:
            actor = request_actor(name)
        except LabelStoreError as err:
            st.sidebar.error(str(err))
    st.sidebar.caption(f"Role: **{actor.role}**")
    return actor


def sidebar_filters(store: LabelStore, actor: identity.Actor) -> queue.QueueFilter:
    """Queue filters."""
    pick = {key: st.sidebar.selectbox(key.capitalize(), ["", *values],
                                      format_func=lambda v: v or "any")
            for key, values in views.filter_options(store).items()}
    status = st.sidebar.radio("Show", queue.STATUSES, horizontal=True,
                              index=queue.STATUSES.index(views.opening_status(actor)),
                              help="a reviewer's queue opens on the disagreements")
    # kept in the URL too, so that a reload stays blind
    st.session_state.setdefault("blind", st.query_params.get("blind") == "1")
    blind = st.sidebar.toggle("Blind: hide the suggestion and the other annotators' labels",
                              key="blind",
                              help="Each label records whether the suggestion was on screen; "
                                   "agreement is measured between labels that did not see "
                                   "each other, and the suggestion's on blind labels.")
    if blind:
        st.query_params["blind"] = "1"
    else:
        st.query_params.pop("blind", None)
    return queue.QueueFilter(annotator=actor.name or "", status=status,
                             mix_gold=not identity.may(actor, "gold"), **pick)


def save_label(store: LabelStore, ep_id: int, next_id: int | None) -> None:
    """Save the selected choice and move on (button callback), under the request's own
    identity and in its role."""
    st.session_state.pop("flash", None)
    with shows_errors(show=flash_error) as shown:
        actor = request_actor(st.session_state.get("annotator", ""))
    if shown.failed:
        return
    if not actor.name or st.session_state.get(f"choice:{ep_id}") is None:
        st.session_state.flash = ("warning", "Enter your name and pick a label first.")
        return
    with shows_errors(show=flash_error) as shown:
        saved = views.save_label(store, actor, ep_id, st.session_state)
    if shown.failed:
        return
    st.session_state.setdefault("saved", []).append((ep_id, actor.name, saved.role))
    st.session_state.flash = ("success", saved.message(ep_id))
    if next_id is not None:
        st.session_state.current_id = next_id


def undo_last(store: LabelStore) -> None:
    """Revert the last save of this session (button callback)."""
    saved = st.session_state.get("saved", [])
    if not saved:
        st.session_state.flash = ("warning", "Nothing saved in this session to undo.")
        return
    ep_id, name, role = saved.pop()
    with shows_errors(show=flash_error) as shown:
        actor = request_actor(st.session_state.get("annotator", ""))
        text = views.undo_last(store, actor, ep_id, name, role)
    if shown.failed:
        return
    st.session_state.pop(f"choice:{ep_id}", None)
    st.session_state.current_id = ep_id
    st.session_state.flash = ("info", text)


def show_media(store: LabelStore, ep: dict, visible: list) -> int | None:
    """Video, frame slider with the frame, and the trace plot (the onset overlay from the
    labels this viewer may see); returns the selected frame."""
    video = trace = trace_path = None
    with shows_errors("Video not shown: ", st.warning):  # a path out of the workspace: refused
        video = queue.resolve_media(store, ep.get("video"))
    with shows_errors("Trace not shown: ", st.warning) as shown:  # labelling goes on from video
        trace_path = queue.resolve_media(store, ep.get("trace"))
        trace = load_trace(trace_path) if trace_path else None
    if shown.failed:
        trace = trace_path = None
    n = views.frame_total(trace, cached_count(str(video), video.stat().st_mtime)
                          if video and not trace else 0)
    replay_panel(store, ep, key=f"replay:{ep['id']}",  # falls back to the video
                 onset_frame=views.shown_onset(visible))
    forecast_panel(ep, *forecast.forecast_onset(views.shown_onset(visible), ep, flt_blind()))
    left, right = st.columns([2, 3])
    frame = None
    with left:
        if n:
            frame = st.slider("Frame (marks the failure onset)", 0, n - 1, key=f"frame:{ep['id']}",
                              on_change=views.mark_onset,
                              args=(st.session_state, ep["id"]))
    with right:
        if trace:
            st.image(cached_trace_png(str(trace_path), trace_path.stat().st_mtime, frame or 0))
        else:
            st.info("No simulator trace for this episode (imported video).")
        if video and frame is not None:
            st.image(cached_frame(str(video), video.stat().st_mtime, frame),
                     caption=f"frame {frame}", width=240)
    return frame


def flt_blind() -> bool:
    return bool(st.session_state.get("blind"))


def _pick(key: str, index: int) -> None:
    st.session_state.pop("flash", None)
    st.session_state[key] = index


def choice_buttons(key: str) -> None:
    """The taxonomy in its fixed order, one row per category; each button shows its number key
    (the shortcut) beside the subtype."""
    for category, row in views.choice_rows():
        cols = st.columns([1, 2, 2, 2, 2, 2], vertical_alignment="center")
        cols[0].markdown(f"**{category}**", help=describe(category))
        for col, (i, choice) in zip(cols[1:], row, strict=False):
            col.button(choice.name, key=f"btn:{i}", help=choice.description,
                       shortcut=choice.key, on_click=_pick, args=(key, i), width="stretch",
                       wrap=True, type="primary" if st.session_state[key] == i else "secondary")


def label_panel(store: LabelStore, ep: dict, next_id: int | None,
                actor: identity.Actor, visible: list) -> None:
    """Suggestion, the labels this viewer may see, taxonomy buttons, note, save-and-next and
    undo."""
    ep_id, name = ep["id"], actor.name or ""
    current = store.labels(ep_id)
    sugg = ep.get("suggestion")
    key = f"choice:{ep_id}"
    shown = bool(sugg) and not st.session_state.get("blind")
    st.session_state[f"sugg_shown:{ep_id}"] = shown  # what the label will record
    if shown:
        st.info(f"Suggestion: **{sugg['category']} / {sugg.get('subtype') or '-'}**: "
                f"{sugg.get('evidence', '')}")
        index = queue.suggestion_choice(sugg)
        if index is not None:
            st.button("Apply the suggestion", key="apply_suggestion", shortcut="A",
                      on_click=_pick, args=(key, index),
                      help="picks the suggested label; it is saved only with S")
    if visible:  # the labels this episode already has (latest per annotator)
        st.dataframe(views.labels_table(visible), hide_index=True)
    if key not in st.session_state:  # the person's own label only: never the suggestion
        st.session_state[key] = queue.preselect(current, name)
    st.caption("Keys: 1-9, 0 and U pick a label, "
               + ("A applies the suggestion, " if shown else "")
               + "S saves and moves on, Z undoes the last save.")
    choice_buttons(key)
    st.session_state.setdefault(f"onset:{ep_id}", False)
    st.checkbox("Record the slider's frame as the onset (ticked when you move the slider)",
                key=f"onset:{ep_id}", on_change=views.onset_toggled,
                args=(st.session_state, ep_id))
    views.onset_drawn(st.session_state, ep_id)
    st.text_input("Note", key=f"note:{ep_id}", max_chars=NOTE_MAX)
    st.radio("Confidence", [1.0, 0.5], format_func=lambda v: "sure" if v == 1.0 else "unsure",
             horizontal=True, key=f"conf:{ep_id}")
    if identity.may(actor, "adjudicate"):
        st.checkbox("Adjudicate (this is the final label)", key=f"adjudicate:{ep_id}")
    if identity.may(actor, "gold"):
        st.checkbox("Gold (the fixed answer annotators are checked against, unmarked in their "
                    "queues)", key=f"gold:{ep_id}")
    a, b = st.columns(2)
    a.button("Save and next", type="primary", shortcut="S", on_click=save_label,
             args=(store, ep_id, next_id), key="save")
    b.button("Undo last save", shortcut="Z", on_click=undo_last, args=(store,), key="undo")


def label_tab(store: LabelStore, flt: queue.QueueFilter, actor: identity.Actor) -> None:
    """The queue and the episode being labelled."""
    listed = queue.failure_queue(store, flt)
    if st.sidebar.radio("Queue order", forecast.ORDERS, horizontal=True, key="order",
                        help="forecast: the highest failure score of the fixture detector "
                             "first (scored with the task held out)") == "forecast":
        listed = forecast.order_by_forecast(listed, store)
    st.caption(f"{plural(len(listed), 'episode')} in the queue")
    if listed.empty:
        st.info("No failure episode matches these filters.")
        return
    ids = listed.id.tolist()
    cur, pos, nxt = views.queue_place(ids, st.session_state.get("current_id"))
    titles = {e["id"]: queue.episode_title(e) for e in listed.to_dict("records")}
    cur = st.selectbox("Episode", ids, index=pos, format_func=titles.get)
    st.session_state.current_id = cur
    ep = store.episode(cur)
    if ep.get("instruction"):
        st.markdown(f"**Instruction:** {ep['instruction']}")
    visible = queue.visible_labels(store.labels(cur), actor.name, bool(flt_blind()),
                                   identity.may(actor, "gold"))
    show_media(store, ep, visible)
    label_panel(store, ep, nxt, actor, visible)


keys_to_the_page()
with shows_errors():
    store = choose_store()
    actor = who_labels()
    flash = st.session_state.get("flash")  # kept until the person acts (a finished render's
    if flash:                                # rerun does not take it away)
        getattr(st, flash[0])(flash[1])
    if not store.counts()["failures"]:
        st.info("The store holds no failure episodes yet. Run `tap evaluate` to fill it from "
                "rollouts, or import a folder of MP4 failure videos below.")
        exchange_tab(store, actor)
        st.stop()
    flt = sidebar_filters(store, actor)
    tab_label, tab_summary, tab_io = st.tabs(["Label", "Summary", "Import / export"])
    with tab_label:
        label_tab(store, flt, actor)
    with tab_summary:
        summary_tab(store, actor, flt_blind())
    with tab_io:
        exchange_tab(store, actor)
