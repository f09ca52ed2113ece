"""LeRobot v3.0 datasets in and out, with pyarrow and PyAV only (lerobot is not a dependency).

Frames and actions. A workbench `Episode` holds T+1 observations and T actions; every LeRobot
frame carries an action. `export_lerobot(..., last_frame="pad")` (the default) keeps all T+1
observations and gives the final one a *hold* action (zero translation and rotation, the last
gripper command: the robot stays where it is), marked by the frame columns
`tap.action_is_pad` = True and `next.done` = True. `last_frame="drop"` writes T frames
instead (the final observation is lost). On import a padded final action is removed again,
so a round trip gives back the same arrays; for a foreign dataset of N frames the last
frame's action has no next observation and is dropped (N frames, N - 1 actions).
Segmentation maps are not exported (a lossy video would corrupt category ids).

Modules: `format` (the layout, info.json and its checks, paths confined to the dataset),
`video` (encoding and decoding), `tables` (the parquet files: the only pyarrow user, imported
at call time), `export`, `import_` (import rules: its docstring) and `upload` (dataset zips).
"""

from tap_core.data.lerobot.export import export_lerobot
from tap_core.data.lerobot.import_ import import_lerobot, read_lerobot_info
from tap_core.data.lerobot.upload import unpack_dataset_zip
from tap_core.data.lerobot.video import available_video_codecs

__all__ = ["available_video_codecs", "export_lerobot", "import_lerobot", "read_lerobot_info",
           "unpack_dataset_zip"]
