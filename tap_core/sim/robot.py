"""The WidowX 250's constants the scene, tasks and play share: its home pose, the top-down
gripper orientation and the layout of the proprio state."""

from __future__ import annotations

import numpy as np

STATE_DIM = 13
STATE_LAYOUT = (("ee_pos", 3), ("ee_axis_angle", 3), ("gripper_opening", 1), ("joints", 6))
# Menagerie's home pose points the gripper forward; episodes start from this top-down pose.
HOME_EE_POS = (0.22, 0.0, 0.15)
MENAGERIE_HOME = (0.0, -0.96, 1.16, 0.0, -0.3, 0.0)
TOP_DOWN = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # site x -> -z
