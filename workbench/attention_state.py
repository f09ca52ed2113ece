"""What the Attention page's panels share: its policies, episodes and maps loaded once per
version (Streamlit caches), and each column's title."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import streamlit as st

from tap_core.attention.gradcam import AttentionConfig
from tap_core.checkpoint import ROLES, CheckpointEntry
from tap_core.data.collect import expert_episode
from tap_core.data.episode import Episode, read_episode
from tap_core.views import attention as views


@st.cache_resource(show_spinner=False, max_entries=16)
def load_policy(path: str, mtime: float):
    """A checkpoint, a Qwen2.5-VL FAST folder or a policy spec, loaded once per version."""
    return views.load_any_policy(path)


def title(role: str, entry: CheckpointEntry) -> str:
    """A column's title: the one typed in its title box, else its default."""
    return views.typed_title(str(st.session_state.get(f"title_{role}") or ""), role, entry)


def loaded(chosen) -> tuple[dict, dict]:
    """({title: policy}, {title: goal kind}) of the chosen columns."""
    return ({title(r, e): load_policy(*views.entry_ref(e)) for r, e in chosen.items()},
            {title(r, e): ROLES[r].goal for r, e in chosen.items()})


@st.cache_resource(show_spinner=False, max_entries=64)
def load_episode(path: str, mtime: float) -> Episode:
    """An episode (arrays memory-mapped), read once per file version."""
    return read_episode(path)


def episode_at(path: Path) -> Episode:
    return load_episode(str(path), stamp(path))


@st.cache_resource(show_spinner="Rendering the live scene...", max_entries=32)
def live_episode(task: str, scenario: str, seed: int, steps: int, size: int) -> Episode:
    """A short expert rollout in the live sim, as an episode (frames, seg, actions, states)."""
    return expert_episode(task, scenario, seed=seed, steps=steps, image_size=size)


@st.cache_data(show_spinner=False, max_entries=512)
def compute_map(role: str, ckpt: str, stamp: float, source: tuple, frame: int,
                instruction: str, cfg: tuple) -> np.ndarray:
    """One raw map (H, W) of one checkpoint on one frame (cached per every input)."""
    return views.frame_map(load_policy(ckpt, stamp), episode_of(source), frame, instruction,
                           role, AttentionConfig(*cfg))


@st.cache_data(show_spinner="Scaling over the episode...", max_entries=64)
def episode_scale(role: str, ckpt: str, stamp: float, source: tuple, instruction: str,
                  cfg: tuple) -> float:
    """A model's 'shared' colour scale over the episode (cached per every input)."""
    return views.episode_scale(load_policy(ckpt, stamp), episode_of(source), instruction, role,
                               AttentionConfig(*cfg))


def episode_of(source: tuple) -> Episode:
    """The episode a source key names: ('episode', path, mtime) or ('live', task, ...)."""
    if source[0] == "episode":
        return load_episode(source[1], source[2])
    return live_episode(*source[1:])


@st.cache_data(show_spinner=False)
def stamp(path) -> float:
    return views.episode_stamp(path)
