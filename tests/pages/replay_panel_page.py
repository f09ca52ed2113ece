"""A one-panel page for testing workbench.replay_panel with AppTest: the episode id (and an
onset frame) come from session state."""

import streamlit as st

from tap_core.store import LabelStore
from tap_core.workspace import default_db_url
from workbench.replay_panel import replay_panel

store = LabelStore(default_db_url())
episode = store.episode(int(st.session_state["episode_id"]))
replay_panel(store, episode, key="rp", onset_frame=st.session_state.get("onset"))
store.close()
