"""Replays of stored evaluation episodes, rendered on demand at a chosen size from the policy
camera and a close-up camera.

A trace holds the physics state of every step (`Trace.states`, since version 3), so a replay
restores each state and renders it: no physics step and no policy call decide what is shown, and
the replay is the recorded episode on any machine and with any renderer (MuJoCo leaves a
rollout's body positions at the last substep's start after mj_step, so its frames lag the
stored state by one substep of motion, a few 1e-4 m; a restored frame shows the state itself).
The policy's agreement
with the stored actions is measured on the restored frames as information ("acts within 4e-4 of
the stored actions"), never as a reason to refuse; a replay is refused only when the stored
states do not fit the scene (other bodies, other sizes). Older traces fall back to driving their
stored actions (version 2) or the policy (version 1) through the simulator, checked against the
trace in millimetres: a warning from 1 mm, a refusal from 1 cm.

MP4s are cached in `<workspace>/replays/<uid>-<camera>-<size>-<overlays>.mp4`, so a second
open is instant. Imported real-robot videos (source "import") have no simulator and are never
replayed: they keep their native resolution.

One idea per module: `config` (size, cameras, errors), `source` (a store row's trace,
perturbation and policy), `checks` (drift, scene fit, the policy's agreement), `simulation`
(restore or simulate again; overlays), `cache` (the MP4s and the last replays in memory),
`background` (renders in a thread for the pages), `recording` (Rerun .rrd files).
"""

# moved to the modules below; imported here for callers
from tap_core.evaluation.replay.background import Render, render_in_background
from tap_core.evaluation.replay.cache import RECENT as _RECENT  # noqa: F401 (tests clear it)
from tap_core.evaluation.replay.cache import (
    replay_episode,
    replay_notes,
    replay_videos,
    video_paths,
)
from tap_core.evaluation.replay.config import (
    DEFAULT_SIZE,
    MAX_SIZE,
    MIN_SIZE,
    NotReplayable,
    ReplayConfig,
    ReplayError,
    ReplayMismatch,
    check_size,
)
from tap_core.evaluation.replay.recording import recording_bytes, recording_file
from tap_core.evaluation.replay.simulation import Replay, compose, simulate, with_states
from tap_core.evaluation.replay.source import episode_roots, replay_source
from tap_core.sim.overlays import Overlays
from tap_core.sim.views import CAMERAS, CLOSEUP, POLICY_CAMERA

__all__ = [
    "CAMERAS", "CLOSEUP", "DEFAULT_SIZE", "MAX_SIZE", "MIN_SIZE", "POLICY_CAMERA",
    "NotReplayable", "Overlays", "Render", "Replay", "ReplayConfig", "ReplayError",
    "ReplayMismatch", "check_size", "compose", "episode_roots", "recording_bytes",
    "recording_file", "render_in_background", "replay_episode", "replay_notes", "replay_source",
    "replay_videos", "simulate", "video_paths", "with_states",
]
